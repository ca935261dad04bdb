"""Learning benchmark: evaluation return against env steps and wall-clock, by task and tree depth.

    python benchmarks/learning.py cartpole-swingup walker-walk --depths 0 --seeds 5 --out DIR

Each (task, depth) is one `stmax train` run with ``--seeds N`` vmapped seeds (the task's config with
its GPU-sized top level unless ``--preset`` says otherwise, ``tree.depth`` set, plus ``--set``
overrides), written to ``DIR/<task>-depth<d>/``. The script then prints a table (deterministic
evaluation return, mean +- std over seeds, at the end and at fixed env-step budgets; env steps per
second of training; wall-clock; peak device memory) and writes ``DIR/learning.json``. Results of each
run are on disk as soon as it finishes, so an interrupted benchmark keeps what it measured; a run
directory that already holds a complete run is reused, not retrained (``--force`` retrains).
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

from stmax_mjx import config, train  # noqa: E402


def curve(run_dir: pathlib.Path, mode: str = "mean") -> dict[str, list[float]]:
    """Evaluation curve of a run: env steps, wall time, mean and std over seeds of the per-seed means."""
    rows = [r for r in train.read_metrics(run_dir) if r["kind"] == "eval" and r["mode"] == mode]
    per_seed = np.array([r["per_seed_mean"] for r in rows]) if rows else np.zeros((0, 0))
    return {
        "env_steps": [r["env_steps"] for r in rows],
        "time": [r["time"] for r in rows],
        "mean": per_seed.mean(1).tolist() if rows else [],
        "std": per_seed.std(1).tolist() if rows else [],
    }


def at_budget(c: dict[str, list[float]], steps: int) -> tuple[float, float] | None:
    """(mean, std) of the last evaluation at or before ``steps`` env steps."""
    idx = [i for i, s in enumerate(c["env_steps"]) if s <= steps]
    return (c["mean"][idx[-1]], c["std"][idx[-1]]) if idx else None


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("tasks", nargs="+")
    p.add_argument("--depths", default="0", help="comma-separated tree depths")
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--steps", type=int, help="env steps per seed (default: the task's config)")
    p.add_argument("--budgets", default="", help="comma-separated env-step budgets for the table")
    p.add_argument("--preset", default="gpu", choices=["cpu", "gpu", "none"])
    p.add_argument("--set", nargs="+", action="extend", default=[], metavar="KEY=VALUE")
    p.add_argument("--out", default="benchmarks/results/learning")
    p.add_argument("--force", action="store_true", help="retrain runs that already exist")
    args = p.parse_args(argv)
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    budgets = [int(float(b)) for b in args.budgets.split(",") if b]
    results = []
    for task in args.tasks:
        for depth in (int(d) for d in args.depths.split(",")):
            overrides = [f"tree.depth={depth}", f"train.num_seeds={args.seeds}", *args.set]
            if args.steps:
                overrides.append(f"train.total_env_steps={args.steps}")
            cfg = config.load(task, overrides=overrides, preset=args.preset)
            run_dir = out / f"{task}-depth{depth}"
            if (run_dir / "summary.json").is_file() and not args.force:
                summary = json.loads((run_dir / "summary.json").read_text())
                print(f"[learning] reusing {run_dir}", file=sys.stderr)
            else:
                print(f"[learning] {task} depth {depth}: {args.seeds} seeds x "
                      f"{cfg.num_iterations * cfg.batch_size} env steps -> {run_dir}", file=sys.stderr)
                summary = train.train(cfg, run_dir, force=True, progress=True)
            c = curve(run_dir)
            results.append({"task": task, "depth": depth, "seeds": args.seeds, "summary": summary,
                            "curve": c, "curve_sample": curve(run_dir, "sample"),
                            "budgets": {str(b): at_budget(c, b) for b in budgets}})
            (out / "learning.json").write_text(json.dumps(results, indent=2))
    print_table(results, budgets)
    return 0


def print_table(results: list[dict], budgets: list[int]) -> None:
    head = ["task", "depth", "seeds", "env steps", "final return", *[f"@{b / 1e6:g}M" for b in budgets],
            "steps/s", "wall s", "peak MiB", "device"]
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    for r in results:
        s, c = r["summary"], r["curve"]
        final = f"{c['mean'][-1]:.1f} ± {c['std'][-1]:.1f}" if c["mean"] else "-"
        cells = [r["task"], str(r["depth"]), str(r["seeds"]), f"{s['env_steps_per_seed']:.3g}", final]
        for b in budgets:
            v = r["budgets"][str(b)]
            cells.append(f"{v[0]:.1f} ± {v[1]:.1f}" if v else "-")
        mem = s.get("peak_device_bytes")
        cells += [f"{s['steps_per_s']:.3g}" if s.get("steps_per_s") else "-", f"{s['wall_time_s']:.0f}",
                  f"{mem / 2**20:.0f}" if mem else "-", s.get("device", "?")]
        print("| " + " | ".join(cells) + " |")


if __name__ == "__main__":
    sys.exit(main())
