"""Render docs/variance.md's tables (and a figure per task) from variance studies' JSON.

    python benchmarks/variance_report.py [DIR ...]           # rewrite the block in docs/variance.md
    python benchmarks/variance_report.py --check             # exit 1 where the doc differs
    python benchmarks/variance_report.py DIR --doc FILE --figures FOLDER

Each ``DIR`` (default: the committed folders, ``STUDIES``) is a `benchmarks/variance_study.py`
folder: ``DIR/<task>/<stage>/<job>.json`` written by ``stmax variance --json``. Several folders
(e.g. one per machine) merge into one set of tables; a job measured in two of them is an error.
The block between ``<!-- variance:tables -->`` and ``<!-- /variance -->`` is owned by this script.
Per task and stage, one row per measured configuration (job and depth): the proposal group's
figures (seed-aggregated, bootstrap 95% intervals) and, beside each, its ratio to the depth-0
configuration of the same stage (same seeds and batch keys; paired bootstrap intervals,
recomputed from the Gram matrices the JSON keeps) and the paper's gamma^(2d).
"""

from __future__ import annotations

import argparse
import json
import pathlib
import re
import sys

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from stmax_mjx import variance  # noqa: E402
from stmax_mjx.variance.command import format_normaliser  # noqa: E402

DOC = ROOT / "docs" / "variance.md"
# The committed study folders that docs/variance.md renders (the default of DIR).
STUDIES = (ROOT / "benchmarks" / "results" / "cpu" / "variance-2026-12-16",
           ROOT / "benchmarks" / "results" / "cpu" / "variance-leaf-2026-12-22")
STAGE_TITLES = {"init": "initial parameters", "r30": "checkpoints at 30% of the final return",
                "r70": "checkpoints at 70% of the final return"}
_BLOCK = re.compile(r"(<!-- variance:tables -->\n)(.*?)(<!-- /variance -->)", re.S)


def fmt(x: float | None) -> str:
    if x is None:
        return "inf"
    return f"{x:.3g}"


def ci(v: dict, name: str, none: str = "inf") -> str:
    """``x [lo, hi]``; ``none`` for a missing point (inf for a figure, n/a for a ratio)."""
    lo, hi = v[f"{name}_ci"]
    point = fmt(v[name]) if v[name] is not None else none
    return f"{point} [{fmt(lo)}, {fmt(hi)}]"


def read(studies: list[pathlib.Path]) -> dict[str, dict[str, dict[str, dict]]]:
    """``{task: {stage: {job: document}}}`` over the study folders."""
    out: dict = {}
    seen: dict[tuple[str, str, str], pathlib.Path] = {}
    for study in studies:
        for path in sorted(study.glob("*/*/*.json")):
            task, stage, job = path.parts[-3], path.parts[-2], path.stem
            if task in ("runs", "logs"):
                continue
            if (task, stage, job) in seen:
                raise SystemExit(f"variance_report: {task} {stage} {job} is in both {seen[task, stage, job]} "
                                 f"and {path}")
            seen[task, stage, job] = path
            out.setdefault(task, {}).setdefault(stage, {})[job] = json.loads(path.read_text())
    return out


def calls(study: pathlib.Path) -> tuple[list[dict], bool]:
    """The folder's study calls (``study.json``) and whether it is a tiny validation."""
    path = study / "study.json"
    meta = json.loads(path.read_text()) if path.is_file() else {}
    return meta.get("calls", []), bool(meta.get("tiny"))


def stage_rows(docs: dict[str, dict], bootstrap: int = 1000) -> list[list[str]]:
    base = next((c for d in docs.values() for c in d["configs"] if c["depth"] == 0), None)
    rows = []
    order = sorted(docs, key=lambda j: (not j.startswith("sweep"), j))
    for job in order:
        doc = docs[job]
        for c in doc["configs"]:
            v = c["groups"]["proposal"]
            d = c["depth"]
            g2 = doc["gamma"] ** (2 * d)
            if base is not None and d > 0:
                Kn, Kd = variance.load_gram(c, "proposal"), variance.load_gram(base, "proposal")
                if Kn.shape == Kd.shape:
                    idx = variance.bootstrap_indices(Kn.shape[0], Kn.shape[1], bootstrap)
                    r = variance.ratio(Kn, Kd, idx)
                    raw, nv = ci(r, "variance", "n/a"), ci(r, "normalized_variance", "n/a")
                else:
                    raw = nv = "(other seeds/batches)"
            else:
                raw = nv = ""
            rows.append([job, str(d), ci(v, "variance"), raw, ci(v, "normalized_variance"), nv,
                         f"{g2:.3f}" if d else "1", ci(v, "cosine")])
    return rows


# ``--design leaf`` jobs (benchmarks/variance_study.py): GROUP-dD (a run of that depth at its own
# checkpoints), GROUP-shared and GROUP-shared-betaB (one set of parameters at every depth).
LEAF_JOB = re.compile(r"^(?P<group>.+?)-(?:d(?P<depth>\d+)|shared(?:-beta(?P<beta>[^-]+))?)$")


def is_leaf(doc: dict) -> bool:
    """Whether a measurement has the learned leaf's gradient (a ``--design leaf`` job)."""
    return any("leaf" in c["groups"] for c in doc["configs"])


def leaf_rows(task: str, docs: dict[str, dict]) -> list[list[str]]:
    """One row per leaf measurement (``docs``: ``--design leaf`` jobs) and depth: the leaf
    group's figures and, for a shared measurement, their ratios to its lowest depth (paired: same
    seeds and batches) beside the bound's gamma^(2 (d - d0) m); a run at its own checkpoints has
    no paired ratio."""
    import tasks

    dt = tasks.describe(task)["control_timestep"]
    rows = []
    for job in sorted(docs):
        doc = docs[job]
        m = LEAF_JOB.match(job)
        group = m["group"] if m else job
        params = ("own run" if m and m["depth"] else "shared"
                  + (f", beta {m['beta']}" if m and m["beta"] else ""))
        for c in doc["configs"]:
            v = c["groups"].get("leaf")
            if v is None:
                continue
            d, es = c["depth"], int(c.get("tree", {}).get("edge_steps", 1))
            rat = c.get("ratio_to_base", {}).get("leaf")
            raw = ci(rat, "variance", "n/a") if rat else ""
            nv = ci(rat, "normalized_variance", "n/a") if rat else ""
            bound = f"{rat['gamma_2d']:.3f} (to d{rat['base_depth']})" if rat else ""
            rows.append([group, params, str(d), str(es), f"{lookahead_s(c, dt):.2f}", ci(v, "variance"), raw,
                         ci(v, "normalized_variance"), nv, bound, ci(v, "cosine")])
    return rows


LEAF_HEAD = ["group", "parameters", "depth", "edge steps", "look-ahead (s)", "leaf variance tr Cov",
             "ratio to lowest depth", "normalised variance", "ratio to lowest depth",
             "gamma^(2 (d - d0) m)", "cosine"]


def checkpoints(src: dict) -> str:
    """``checkpoint iterations per seed ..., returns ... of final ...``; empty at initial
    parameters."""
    if src.get("initial"):
        return ""
    return (f"checkpoint iterations per seed {src.get('iterations')}, returns "
            f"{[round(x, 1) for x in src.get('returns', [])]} of final "
            f"{[round(x, 1) for x in src.get('final_returns', [])]}")


def lookahead_s(config: dict, dt: float) -> float:
    """A configuration's look-ahead in seconds: depth x edge steps x the control timestep."""
    return config["depth"] * int(config.get("tree", {}).get("edge_steps", 1)) * dt


def table(head: list[str], rows: list[list[str]]) -> list[str]:
    """A Markdown table's lines, then a blank line."""
    return ["| " + " | ".join(head) + " |", "|" + "---|" * len(head),
            *["| " + " | ".join(r) + " |" for r in rows], ""]


def cards(docs) -> str:
    """The devices and dates the measurements ran on."""
    return ", ".join(sorted({f"{d['device']} {d['date']}" for d in docs}))


def render(studies: list[pathlib.Path], figures: pathlib.Path, write: bool = True) -> str:
    data = read(studies)
    if not data:
        raise SystemExit(f"variance_report: no study JSON under {', '.join(map(str, studies))}"
                         "/<task>/<stage>/")
    lines = ["Study commands (each call measures the listed jobs whose JSON is not there yet; each "
             "JSON also keeps its own `stmax variance` command):", ""]
    n = 0
    for study in studies:
        found, tiny = calls(study)
        for c in found:
            n += 1
            lines.append(f"{n}. `{c['command']}` ({c.get('date', '?')})"
                         + (" (**tiny size: a validation, not results**)" if tiny else ""))
    lines.append("")
    any_doc = next(iter(next(iter(data.values())).values()))
    any_leaf = any(is_leaf(d) for st in data.values() for docs in st.values() for d in docs.values())
    first = next(iter(any_doc.values()))
    lines.append(f"Each measurement: {first['seeds']} seeds x {first['batches']} batches of "
                 f"{first['num_envs']} envs x {first['num_steps']} steps, warm-up {first['warmup']}, "
                 f"{first['bootstrap']} bootstrap replicates; gamma = {first['gamma']}. "
                 "Group: the proposal phi" + ("; in the learned leaf's tables, the leaf score's "
                 "parameters theta" if any_leaf else "") + ". Intervals: bootstrap 95% over batches.")
    lines.append("")
    head = ["config", "depth", "variance tr Cov", "ratio to depth 0", "normalised variance",
            "ratio to depth 0", "gamma^2d", "cosine"]
    for task, stages in data.items():
        for stage in ("init", "r30", "r70"):
            if stage not in stages:
                continue
            docs = stages[stage]
            value = {j: d for j, d in docs.items() if not is_leaf(d)}
            leaf = {j: d for j, d in docs.items() if is_leaf(d)}
            if value:
                where = checkpoints(next(iter(value.values()))["source"])
                lines.append(f"**{task}, {STAGE_TITLES.get(stage, stage)}**"
                             f"{f' ({where})' if where else ''}; measured on {cards(value.values())}")
                lines.append("")
                lines += table(head, stage_rows(value))
            if leaf:
                norms = sorted({format_normaliser(d) for d in leaf.values()})
                lines.append(f"**{task}, {STAGE_TITLES.get(stage, stage)}, the learned leaf's "
                             f"gradient**; measured on {cards(leaf.values())}; "
                             f"normaliser: {'; '.join(norms)}")
                lines.append("")
                lines += table(LEAF_HEAD, leaf_rows(task, leaf))
                runs = [f"- {job}: {checkpoints(d['source'])}" for job, d in sorted(leaf.items())
                        if checkpoints(d["source"])]
                lines += [*runs, ""] if runs else []
        if any(not is_leaf(d) for docs in stages.values() for d in docs.values()):
            name = plot(task, stages, figures).name if write else f"variance-{task}.png"
            lines.append(f"![{task}](figures/{name})")
            lines.append("")
        if any(is_leaf(d) for docs in stages.values() for d in docs.values()):
            name = plot_leaf(task, stages, figures).name if write else f"variance-leaf-{task}.png"
            lines.append(f"![{task}, the learned leaf](figures/{name})")
            lines.append("")
    return "\n".join(lines)


def plot(task: str, stages: dict, folder: pathlib.Path) -> pathlib.Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    def num(x):
        return np.nan if x is None else float(x)

    fig, ax = plt.subplots(figsize=(6, 4))
    finite = []
    for stage, docs in stages.items():
        cfgs = [c for job in ("sweep", "sweep-w32") if job in docs for c in docs[job]["configs"]]
        nv = [c["groups"]["proposal"] for c in cfgs]
        d = [c["depth"] for c in cfgs]
        y = np.array([num(v["normalized_variance"]) for v in nv])
        lo = np.array([num(v["normalized_variance_ci"][0]) for v in nv])
        hi = np.array([num(v["normalized_variance_ci"][1]) for v in nv])
        ok = np.r_[y, hi][np.isfinite(np.r_[y, hi])]
        finite += list(ok)
        hi = np.where(np.isnan(hi), 10 * ok.max() if ok.size else np.nan, hi)  # unbounded: drawn to 10x
        (line,) = ax.plot(d, y, marker="o", label=STAGE_TITLES.get(stage, stage))
        ax.fill_between(d, lo, hi, color=line.get_color(), alpha=0.2, lw=0)
    if any(v > 0 for v in finite):
        ax.set_yscale("log")
    ax.set_xticks(sorted({c["depth"] for docs in stages.values() for doc in docs.values()
                          for c in doc["configs"]}))
    ax.set_xlabel("tree depth (4: max_width 32)")
    ax.set_ylabel("normalised variance of the proposal gradient")
    return save(fig, ax, task, folder / f"variance-{task}.png", 8)


def save(fig, ax, title: str, out: pathlib.Path, legend_size: int) -> pathlib.Path:
    """Title, grid and legend on ``ax``; ``fig`` written to ``out`` and closed."""
    import matplotlib.pyplot as plt

    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=legend_size)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def plot_leaf(task: str, stages: dict, folder: pathlib.Path) -> pathlib.Path:
    """The leaf group's normalised variance against look-ahead seconds (depth x edge steps x
    control timestep), one line per shared measurement (group, beta) and stage, with its 95%
    interval."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    import tasks

    dt = tasks.describe(task)["control_timestep"]
    fig, ax = plt.subplots(figsize=(7, 4.5))
    positive = False
    for stage, docs in stages.items():
        for job in sorted(docs):
            m = LEAF_JOB.match(job)
            if not is_leaf(docs[job]) or not m or m["depth"]:
                continue
            pts = [(lookahead_s(c, dt), c["groups"]["leaf"]) for c in docs[job]["configs"]
                   if "leaf" in c["groups"]]
            x = np.array([p[0] for p in pts])
            nv = [(g["normalized_variance"], *g["normalized_variance_ci"]) for _, g in pts]
            y, lo, hi = (np.array([np.nan if t[i] is None else float(t[i]) for t in nv]) for i in range(3))
            (line,) = ax.plot(x, y, marker="o", label=f"{job}, {STAGE_TITLES.get(stage, stage)}")
            ax.fill_between(x, lo, np.where(np.isnan(hi), np.nanmax(np.r_[y, lo, 0.0]) * 10, hi),
                            color=line.get_color(), alpha=0.15, lw=0)
            positive |= bool(np.any(y[np.isfinite(y)] > 0))
    if positive:
        ax.set_xscale("log")
        ax.set_yscale("log")
    ax.set_xlabel("look-ahead (s): depth x edge steps x control timestep")
    ax.set_ylabel("normalised variance of the leaf gradient")
    return save(fig, ax, f"{task}: the learned leaf's gradient", folder / f"variance-leaf-{task}.png", 6)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("study", type=pathlib.Path, nargs="*", default=list(STUDIES),
                   help="variance_study.py --out folders (default: the committed ones, STUDIES)")
    p.add_argument("--doc", type=pathlib.Path, default=DOC)
    p.add_argument("--figures", type=pathlib.Path, default=DOC.parent / "figures",
                   help="folder of the per-task figures (written unless --check)")
    p.add_argument("--check", action="store_true", help="exit 1 if the doc differs from the data")
    args = p.parse_args(argv)
    text = args.doc.read_text()
    if not _BLOCK.search(text):
        print(f"variance_report: {args.doc} has no <!-- variance:tables --> ... <!-- /variance --> block",
              file=sys.stderr)
        return 2
    body = render(args.study, args.figures, write=not args.check)
    new = _BLOCK.sub(lambda m: m.group(1) + body + "\n" + m.group(3), text)
    if args.check:
        return 0 if new == text else 1
    args.doc.write_text(new)
    print(f"variance_report: rewrote {args.doc}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
