"""Draw docs/figures/tree.png: the schematic of one SoftTreeMax decision (docs/algorithm.md).

A depth-3 tree with ``branching = [3, 2, 2]``: the root state, K = 3 root candidates from the
proposal, two behaviour levels, 12 leaves with their leaf scores, one episode end inside the tree
(its leaves do not bootstrap), one non-finite leaf (left out), the per-candidate logits and the
distribution over candidates. The numbers in the bar chart are illustrative, not computed.

    python docs/figures/tree_schematic.py            # writes docs/figures/tree.png
    python docs/figures/tree_schematic.py --out x.png
"""

from __future__ import annotations

import argparse
import pathlib

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.patches import FancyBboxPatch  # noqa: E402

OUT = pathlib.Path(__file__).with_name("tree.png")
BRANCHING = (3, 2, 2)
COLOURS = ("#1f77b4", "#ff7f0e", "#2ca02c")
ENDED_LEVEL2 = 5      # level-2 node whose step ends the episode (its leaves: G = R)
INVALID_LEAF = 7      # leaf whose physics turned non-finite (not in S_2)
PROBS = (0.22, 0.13, 0.65)
CHOSEN = 2            # index of k* in the bar chart

Y = {0: 9.0, 1: 7.0, 2: 5.0, 3: 3.0}   # root, levels 1..3
LEAF_DX = 1.0


def positions() -> dict[int, list[float]]:
    """x of every node per level (leaves evenly spaced, parents centred over their children)."""
    n_leaves = 1
    for b in BRANCHING:
        n_leaves *= b
    xs = {3: [i * LEAF_DX for i in range(n_leaves)]}
    for level in (2, 1, 0):
        b = BRANCHING[level] if level < len(BRANCHING) else 1
        child = xs[level + 1]
        xs[level] = [sum(child[i * b:(i + 1) * b]) / b for i in range(len(child) // b)]
    return xs


def node(ax, x, y, colour, label=None, size=0.28, face=None, lw=2.0, fs=12):
    """A circle of radius ``size`` (in y units; markers stay round whatever the axes' aspect)."""
    points = size * 2 * 72 * ax.figure.get_size_inches()[1] * ax.get_position().height / (
        ax.get_ylim()[1] - ax.get_ylim()[0])
    ax.plot([x], [y], "o", ms=points, mfc=face or "white", mec=colour, mew=lw, zorder=3)
    if label:
        ax.text(x, y, label, ha="center", va="center", fontsize=fs, zorder=4)


def draw(out: pathlib.Path) -> None:
    xs = positions()
    fig = plt.figure(figsize=(16, 11))
    ax = fig.add_axes((0.0, 0.33, 1.0, 0.67))
    ax.set_xlim(-5.2, 23.2)
    ax.set_ylim(0.6, 9.7)
    ax.axis("off")

    def candidate_of(level: int, i: int) -> int:
        per = len(xs[level]) // BRANCHING[0]
        return i // per

    # edges
    for level in (1, 2, 3):
        b = BRANCHING[level - 1]
        for i, x in enumerate(xs[level]):
            parent = i // b
            px = xs[level - 1][parent]
            k = candidate_of(level, i)
            ax.plot([px, x], [Y[level - 1] - 0.28, Y[level] + 0.28], color=COLOURS[k], lw=2.2, zorder=1)
    # edge labels
    ax.text(xs[1][0] - 0.55, (Y[0] + Y[1]) / 2 + 0.15,
            r"$a_k = \mathrm{squash}(u_k)$" "\n" r"$u_k \sim \mathcal{N}(\mu_\phi(s), \sigma_\phi(s))$",
            ha="right", va="center", fontsize=12)
    ax.text(xs[2][0] - 0.45, (Y[1] + Y[2]) / 2, "behaviour action\n(proposal | gaussian | uniform)",
            ha="right", va="center", fontsize=11)
    ax.text(xs[3][0] - 0.35, (Y[2] + Y[3]) / 2 + 0.1, "one edge =\none task.step", ha="right",
            va="center", fontsize=11)

    # nodes
    node(ax, xs[0][0], Y[0], "black", "$s$", size=0.36, fs=15)
    for k, x in enumerate(xs[1]):
        node(ax, x, Y[1], COLOURS[k], f"$a_{k + 1}$", size=0.34, fs=14)
    for i, x in enumerate(xs[2]):
        k = candidate_of(2, i)
        ended = i == ENDED_LEVEL2
        node(ax, x, Y[2], COLOURS[k], "end" if ended else None, face="#dddddd" if ended else None,
             fs=9)
    for i, x in enumerate(xs[3]):
        k = candidate_of(3, i)
        ended = i // BRANCHING[2] == ENDED_LEVEL2
        if i == INVALID_LEAF:
            node(ax, x, Y[3], "#999999", r"$\times$", face="#f2f2f2", fs=16)
            ax.text(x, Y[3] - 0.45, "invalid", ha="center", va="top", fontsize=11, color="#555555")
        elif ended:
            node(ax, x, Y[3], COLOURS[k], face="#dddddd")
            ax.text(x, Y[3] - 0.45, "no $W$", ha="center", va="top", fontsize=12)
        else:
            node(ax, x, Y[3], COLOURS[k])
            ax.text(x, Y[3] - 0.45, f"$W_{{{i + 1}}}$", ha="center", va="top", fontsize=13)

    # level annotations (right)
    right = xs[3][-1] + 1.0
    notes = {
        0: "root state $s$ (the env's MJX state)",
        1: "level 1: $K = 3$ root candidates\nfrom the proposal $\\pi_\\phi$ (3 edges)",
        2: "level 2: each node copied\n$b_2 = 2$ times (3 x 2 = 6 edges)",
        3: "level 3 = leaves ($d = 3$):\n$b_3 = 2$ (6 x 2 = 12 edges)",
    }
    for level, text in notes.items():
        ax.text(right, Y[level], text, ha="left", va="center", fontsize=12)
    ax.text(right, Y[2] - 0.65, "grey node: the episode ended on this edge;\n"
            "its leaves sum no later reward\nand do not bootstrap ($\\mathrm{alive} = $ False)",
            ha="left", va="top", fontsize=10.5, color="#333333")
    ax.text(right, Y[3] - 0.7, "pruning (max_width > 0): a level wider\nthan max_width keeps max_width "
            "nodes,\nGumbel top-k on $R + \\gamma^l W$\n(invalid nodes go first)\n\n"
            "invalid ($\\times$): the physics turned\nnon-finite; left out of $S_k$",
            ha="left", va="top", fontsize=10.5, color="#333333")

    # leaf returns and per-candidate logits
    y_br = Y[3] - 1.55
    for k in range(BRANCHING[0]):
        per = len(xs[3]) // BRANCHING[0]
        lo, hi = xs[3][k * per] - 0.3, xs[3][(k + 1) * per - 1] + 0.3
        ax.plot([lo, lo, hi, hi], [y_br + 0.15, y_br, y_br, y_br + 0.15], color=COLOURS[k], lw=2)
        members = [i for i in range(k * per, (k + 1) * per) if i != INVALID_LEAF]
        ax.text((lo + hi) / 2, y_br - 0.2, f"$S_{k + 1}$: {len(members)} valid leaves\n$l_{k + 1}$",
                ha="center", va="top", fontsize=12, color=COLOURS[k])
    # formulas
    box = FancyBboxPatch((0.02, 0.145), 0.96, 0.165, boxstyle="round,pad=0.01",
                         transform=fig.transFigure, facecolor="#f7f7f7", edgecolor="#999999")
    fig.add_artist(box)
    rows = (0.275, 0.220, 0.165)
    fig.text(0.04, rows[0], r"leaf return:  $G_i = R_i + \gamma^d\,W_\theta(s_{d,i})$ if alive, else "
             r"$G_i = R_i$;   $R_i = c\,\sum_{t<d}\,\gamma^t r_t$ along the path;   "
             r"$W_i = W_\theta(s_{d,i})$", fontsize=14)
    fig.text(0.04, rows[1], r"C-SoftTreeMax:  $l_k = \beta\,\gamma^{-d}\ \mathrm{mean}_{i \in S_k}\ G_i$",
             fontsize=14)
    fig.text(0.04, rows[2], r"E-SoftTreeMax:  $l_k = \log\ \mathrm{mean}_{i \in S_k}\ "
             r"\exp(\beta\,\gamma^{-d} G_i)$", fontsize=14)
    fig.text(0.50, rows[1], r"$p = \mathrm{softmax}(l)$;  no valid leaf: $l_k = -10^9$ ($p_k = 0$)",
             fontsize=14)
    fig.text(0.50, rows[2], r"PPO: $\log \pi(k^*|s) = \log\mathrm{softmax}_k(l_k + \log\pi_\phi(a_k|s) - "
             r"\log\pi_{\phi_\mathrm{old}}(a_k|s))[k^*]$", fontsize=13)

    # distribution over candidates
    bx = fig.add_axes((0.08, 0.025, 0.28, 0.095))
    edge = ["black" if k == CHOSEN else "none" for k in range(3)]
    bx.bar(range(1, 4), PROBS, color=COLOURS, edgecolor=edge, linewidth=2)
    bx.set_xticks(range(1, 4), [f"$a_{k}$" for k in range(1, 4)], fontsize=12)
    bx.set_ylim(0, 0.95)
    bx.set_yticks([])
    bx.set_ylabel("$p_k$", fontsize=13)
    bx.spines[["top", "right", "left"]].set_visible(False)
    bx.text(CHOSEN + 1, PROBS[CHOSEN] + 0.03, "$k^*$", ha="center", va="bottom", fontsize=13)
    fig.text(0.40, 0.105, r"executed action:  sample: $a_{k^*}$ with $k^* \sim p$", fontsize=13)
    fig.text(0.40, 0.065, r"argmax: $a_{\arg\max_k p_k}$      mean: $\sum_k p_k\, a_k$", fontsize=13)
    fig.text(0.40, 0.025, "cost: TreeShape.edges = 3 + 6 + 12 = 21 task steps, + 1 executed step",
             fontsize=12, color="#333333")

    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=100)
    plt.close(fig)
    print(f"wrote {out}")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=pathlib.Path, default=OUT)
    draw(p.parse_args().out)


if __name__ == "__main__":
    main()
