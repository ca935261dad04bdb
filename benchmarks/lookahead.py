"""Look-ahead at evaluation: what a tree buys a trained policy with no change to training.

    python benchmarks/lookahead.py RUN_DIR [RUN_DIR ...] --out FILE.json [--episodes 16]
    python benchmarks/lookahead.py RUN_DIR ... --out FILE.json --resume   # go on where it stopped
    python benchmarks/lookahead.py --report FILE.json [FILE.json ...] [--plot FILE.png]  # table / plot
    python benchmarks/lookahead.py --list                       # the grid's rows by index
    python benchmarks/lookahead.py RUN_DIR --out PART.json --rows 0,1,4    # some rows (in parallel)
    python benchmarks/lookahead.py --report PART1.json PART2.json --out ALL.json   # join the parts

Each RUN_DIR is a trained run (any depth; PPO runs too). For each run the script evaluates, on MJX
with full episodes from `stmax eval`'s episode stream, the run's own policy, then the same
parameters planning with a tree of another shape (`stmax eval RUN --set tree.*`): the run's actor is
the proposal, its critic the value leaf, and beta is set per row (the run's learned beta is not
used, so that every run is swept over the same betas). The grid varies one factor at a time around
a base shape (K = 32 root candidates, depth 1, 4 edge steps, beta 1):

    width      K in 8, 32, 128                     (depth 1, 4 edge steps)
    edge steps m in 1, 2, 4, 8, 16                 (K = 32, depth 1)
    depth      [32, 4], [32, 4, 2]                 (4 edge steps)
    beta       0.01, 0.1, 1, 10, 100               (the base shape; beta near 0: a uniform choice)

``--grid core`` is the policy alone, K = 32 with 1 and with 4 edge steps (for the other modes:
``--mode argmax`` executes the most probable candidate, pure selection by the tree; ``--mode
sample`` a candidate drawn from the SoftTreeMax distribution). ``--grid small`` is a 2-row grid
for checking the script. Rows with the same shape share one
compiled rollout (beta is a parameter, not part of the compiled function). Each row records the
deterministic return (mode ``mean``: the softmax-weighted mean of the candidates; ``--mode``
changes it) over ``--episodes`` episodes (mean, std, interquartile mean), the task steps one
decision costs (the tree's edges x edge steps + the executed step; 1 for the policy alone), the
look-ahead in seconds of control (depth x edge steps x control timestep) and the seconds of the
evaluation (its first row of a shape includes compiling). The JSON is rewritten after every row,
so an interrupted sweep keeps what it measured; ``--resume`` skips the rows it already holds.

``--rows`` measures only the grid's rows of those indices (``--list`` prints them), so that shapes
compile and run side by side in several processes, each with its own ``--out``; ``--report`` of the
parts with ``--out`` joins them into one file, rows in grid order, each part's header kept under
``parts``. Joining refuses files of different modes or episode counts, and a row held twice.
"""

from __future__ import annotations

import argparse
import dataclasses
import pathlib
import sys
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

from _common import FORCE_HELP, claim_out, header, table, write_json  # noqa: E402

from stmax_mjx import evaluate, runtime  # noqa: E402


@dataclasses.dataclass(frozen=True)
class Shape:
    """One tree at evaluation (``branching`` empty: the run's own policy)."""

    branching: tuple[int, ...] = ()
    edge_steps: int = 1
    beta: float = 1.0
    factor: str = "run"

    @property
    def label(self) -> str:
        if not self.branching:
            return "run's policy"
        return f"K={'x'.join(map(str, self.branching))} m={self.edge_steps} beta={self.beta:g}"

    def overrides(self) -> list[str]:
        """`stmax eval --set` of this shape, beta left out (set as a parameter per row)."""
        if not self.branching:
            return []
        return [f"tree.depth={len(self.branching)}",
                f"tree.branching=[{','.join(map(str, self.branching))}]",
                f"tree.edge_steps={self.edge_steps}"]


def grid(name: str) -> list[Shape]:
    base = dict(branching=(32,), edge_steps=4, beta=1.0)
    if name == "small":
        return [Shape(), Shape((4,), 2, 1.0, "base")]
    if name == "core":  # for the other modes: the policy alone, one and four edge steps
        return [Shape(), Shape((32,), 1, 1.0, "edge_steps"), Shape(**base, factor="base")]
    # a stopped sweep keeps the most telling rows: first the base, each factor's cheapest other
    # value and beta 0.01 (the candidates' plain average: what the look-ahead adds over averaging),
    # then the rest, cheapest first (the betas share the base's compile)
    rows = [Shape(), Shape(**base, factor="base")]
    rows += [Shape((32,), 1, 1.0, "edge_steps"), Shape((8,), 4, 1.0, "width")]
    rows += [Shape((32,), 4, 0.01, "beta"), Shape((32,), 2, 1.0, "edge_steps")]
    rows += [Shape((32,), 4, b, "beta") for b in (0.1, 10.0, 100.0)]
    rows += [Shape((32,), 8, 1.0, "edge_steps"), Shape((128,), 4, 1.0, "width")]
    rows += [Shape((32, 4), 4, 1.0, "depth"), Shape((32,), 16, 1.0, "edge_steps")]
    rows += [Shape((32, 4, 2), 4, 1.0, "depth")]
    return rows


def iqm(x: np.ndarray) -> float:
    """Interquartile mean: the mean of the middle 50% of the sorted values."""
    x = np.sort(np.asarray(x, np.float64))
    n = x.size
    lo, hi = int(np.floor(0.25 * n)), int(np.ceil(0.75 * n))
    return float(x[lo:hi].mean()) if hi > lo else float(x.mean())


def measure(run_dir: pathlib.Path, shape: Shape, episodes: int, mode: str, seed: int,
            cache: dict) -> dict[str, Any]:
    key = (str(run_dir), shape.branching, shape.edge_steps)
    if key not in cache:
        cache[key] = evaluate.load_policy(run_dir, tree=shape.overrides() or None)
    policy = cache[key]
    if shape.branching:
        net = dict(policy.params["net"], log_beta=jnp.log(jnp.asarray(shape.beta, jnp.float32)))
        policy = dataclasses.replace(policy, params=dict(policy.params, net=net))
    evaluate.check_eval_memory(policy, episodes)
    t0 = time.perf_counter()
    r = evaluate.evaluate_mjx(policy, episodes, mode, seed)
    wall = time.perf_counter() - t0
    dt = policy.control_timestep
    depth = len(shape.branching)
    return {"run": str(run_dir), "task": policy.task.name, "run_depth": policy.run_cfg.tree.depth,
            "factor": shape.factor, "shape": shape.label, "branching": list(shape.branching),
            "depth": depth, "edge_steps": shape.edge_steps if depth else 0,
            "beta": shape.beta if depth else None, "mode": r["mode"], "episodes": episodes,
            "return_mean": r["return_mean"], "return_std": r["return_std"],
            "return_iqm": iqm(r["returns"]), "returns": r["returns"],
            "task_steps_per_decision": policy.model.task_steps_per_decision,
            "lookahead_s": depth * (shape.edge_steps if depth else 0) * dt,
            "control_timestep": dt, "wall_s": wall, "iteration": policy.iteration,
            "env_steps": policy.env_steps}


COLUMNS = [("task", "task", ""), ("factor", "factor", ""), ("shape", "tree at evaluation", ""),
           ("task_steps_per_decision", "task steps / decision", "d"),
           ("lookahead_s", "look-ahead (s)", ".3f"), ("return_mean", "return (mean)", ".1f"),
           ("return_std", "std", ".1f"), ("return_iqm", "IQM", ".1f"), ("wall_s", "eval s", ".0f")]


FACTORS = (("run", "*"), ("base", "o"), ("width", "s"), ("edge_steps", "^"), ("depth", "D"),
           ("beta", "v"))


def plot(payload: dict[str, Any], out: pathlib.Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = payload["rows"]
    names = sorted({r["task"] for r in rows})
    fig, axes = plt.subplots(1, len(names), figsize=(4.2 * len(names), 3.6), squeeze=False)
    for ax, name in zip(axes[0], names, strict=True):
        mine = [r for r in rows if r["task"] == name]
        for i, (factor, marker) in enumerate(FACTORS):  # one colour and marker per factor in every panel
            sel = [r for r in mine if r["factor"] == factor]
            if sel:
                ax.errorbar([r["task_steps_per_decision"] for r in sel], [r["return_mean"] for r in sel],
                            yerr=[r["return_std"] / np.sqrt(r["episodes"]) for r in sel], fmt=marker,
                            color=f"C{i}", capsize=2)
        ax.set_xscale("log")
        ax.set_title(name)
        ax.set_xlabel("task steps per decision")
        ax.set_ylabel(f"return ({mine[0]['mode']}, mean +- s.e.)")
    shown = {r["factor"] for r in rows}
    handles = [plt.Line2D([], [], color=f"C{i}", marker=m, linestyle="", label=f)
               for i, (f, m) in enumerate(FACTORS) if f in shown]
    axes[0][-1].legend(handles=handles, fontsize=7)
    fig.tight_layout()
    fig.savefig(out, dpi=110)


def join(p: argparse.ArgumentParser, args: argparse.Namespace, files: list[dict[str, Any]]
         ) -> dict[str, Any]:
    """The parts ``files`` (one mode) as one payload written to ``args.out``: rows in grid order
    (the policy alone first, then the default grid's shapes, then any other), each part's header
    under ``parts``; refused for parts of different episodes or a (run, shape) held twice."""
    episodes = {f["episodes"] for f in files}
    if len(episodes) > 1:
        p.error(f"--report --out: the files hold {sorted(episodes)} episodes; join files of one count")
    seen: set[tuple[str, str]] = set()
    for f in files:
        for r in f["rows"]:
            key = (r["run"], r["shape"])
            if key in seen:
                p.error(f"--report --out: the row {r['shape']!r} of {r['run']} is in two files")
            seen.add(key)
    claim_out(args, "lookahead")
    order = {s.label: i for i, s in enumerate(grid("default"))}
    rows = [r for f in files for r in f["rows"]]
    rows.sort(key=lambda r: (r["run"], order.get(r["shape"], len(order))))
    parts = [{k: v for k, v in f.items() if k != "rows"} for f in files]
    payload = {**header(None), "episodes": files[0]["episodes"], "mode": files[0]["mode"],
               "parts": parts, "rows": rows}
    write_json(args.out, payload)
    return payload


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run_dirs", nargs="*", type=pathlib.Path, metavar="RUN_DIR")
    p.add_argument("--out", type=pathlib.Path, help="JSON file of the rows")
    p.add_argument("--episodes", type=int, default=16)
    p.add_argument("--mode", default="mean", choices=["mean", "sample", "argmax"])
    p.add_argument("--seed", type=int, default=0, help="seed of the episodes (stmax eval --seed)")
    p.add_argument("--grid", default="default", choices=["default", "core", "small"])
    p.add_argument("--rows", help="comma-separated indices of the grid's rows to measure (--list)")
    p.add_argument("--list", action="store_true", help="print the grid's rows with their indices")
    p.add_argument("--resume", action="store_true", help="keep the rows --out holds, measure the rest")
    p.add_argument("--report", type=pathlib.Path, nargs="+", metavar="FILE",
                   help="table (and --plot) of the rows of these files, nothing run; one mode")
    p.add_argument("--plot", type=pathlib.Path, metavar="FILE.png", help="return against task steps")
    p.add_argument("--force", action="store_true", help=FORCE_HELP)
    args = p.parse_args(argv)
    shapes = grid(args.grid)
    if args.rows is not None:
        try:
            picked = sorted({int(i) for i in args.rows.split(",")})
        except ValueError:
            p.error(f"--rows {args.rows!r}: give comma-separated row indices (--list prints them)")
        bad = [i for i in picked if not 0 <= i < len(shapes)]
        if bad:
            p.error(f"--rows: no row {bad[0]} in grid {args.grid!r} (rows 0 to {len(shapes) - 1})")
    else:
        picked = list(range(len(shapes)))
    if args.list:
        for i in picked:
            print(f"{i:>3}  {shapes[i].factor:<11} {shapes[i].label}")
        return 0
    shapes = [shapes[i] for i in picked]
    if args.report:
        import json

        files = [json.loads(f.read_text()) for f in args.report]
        modes = {f["mode"] for f in files}
        if len(modes) > 1:
            p.error(f"--report: the files hold modes {', '.join(sorted(modes))}; give files of one mode")
        if args.out:
            payload = join(p, args, files)
        else:
            payload = {**files[0], "rows": [r for f in files for r in f["rows"]]}
    else:
        runtime.setup()
        if not args.run_dirs or args.out is None:
            p.error("give RUN_DIRs and --out (or --report FILE)")
        if args.episodes < 1:
            p.error("--episodes must be >= 1")
        for d in args.run_dirs:
            if not (d / "config.yaml").is_file():
                p.error(f"{d} is not a run directory (no config.yaml)")
        payload = {**header(argv), "episodes": args.episodes, "mode": args.mode, "rows": []}
        if args.resume and args.out.exists():
            import json

            payload["rows"] = json.loads(args.out.read_text())["rows"]
        else:
            claim_out(args, "lookahead")
        done = {(r["run"], r["shape"]) for r in payload["rows"]}
        cache: dict = {}
        for run_dir in args.run_dirs:
            for shape in shapes:
                if (str(run_dir), shape.label) in done:
                    continue
                try:
                    row = measure(run_dir, shape, args.episodes, args.mode, args.seed, cache)
                except evaluate.EvalError as e:
                    row = {"run": str(run_dir), "shape": shape.label, "error": str(e)}
                payload["rows"].append(row)
                write_json(args.out, payload)
                if "error" not in row:
                    print(f"{row['task']:<18} {row['shape']:<28} steps/decision "
                          f"{row['task_steps_per_decision']:>5}  return {row['return_mean']:8.1f}"
                          f"  ({row['wall_s']:.0f} s)", flush=True)
            jax.clear_caches()
    print(table([r for r in payload["rows"] if "error" not in r], COLUMNS))
    for r in payload["rows"]:
        if "error" in r:
            print(f"ERROR {r['run']} {r['shape']}: {r['error']}")
    if args.plot:
        plot(payload, args.plot)
        print(f"wrote {args.plot}")
    if args.out:
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
