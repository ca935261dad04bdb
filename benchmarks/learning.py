"""Learning benchmark: evaluation return against env steps and wall-clock, by task and tree depth.

    python benchmarks/learning.py cartpole-swingup walker-walk --depths 0 --seeds 5 --out DIR
    python benchmarks/learning.py cartpole-swingup --depths 1,2 --set tree.variant=E --out DIR
    python benchmarks/learning.py --report --out DIR          # table and plots of what DIR holds
    python benchmarks/learning.py cartpole-swingup --depths 0,1,2,3 --branching 8,2,2 \
        --compile-cache /tmp/jc --precompile 4

Each (task, depth) is one `stmax train` run with ``--seeds N`` vmapped seeds (the task's config with
its GPU-sized top level unless ``--preset`` says otherwise, ``tree.depth`` set, plus ``--set``
overrides), written to ``DIR/<task>-depth<d>[-E][-exact][-distillC][-TAG]/`` (``-E`` for the
E-variant, ``-exact`` for the exact estimator, ``-distillC`` for ``tree.distill_coef = C > 0``, the
default 0.1 included, none for a tree trained without distillation; ``--tag TAG``). The script
then prints a table (deterministic evaluation return, mean +- std over seeds, at the end and at
fixed env-step budgets; the final stochastic (``sample``) and tree-free
(``proposal``: the proposal's mean alone; at depth 0 the ``mean``, its policy being its proposal)
returns; task steps per decision; env steps per second of training; wall-clock; peak device
memory), writes ``DIR/learning.json`` and, per task, ``DIR/learning-<task>-steps.png`` and
``-time.png`` (return against env steps and against wall-clock, min..max band over seeds).

Results of each run are on disk as they come (``metrics.jsonl`` per iteration), so an interrupted
benchmark keeps what it measured: ``--report`` trains nothing and tabulates every run directory in
``DIR``, a run cut short included (marked ``partial``). Running the same command again goes on where
it stopped: a complete run is reused, a run cut short after a checkpoint is resumed from it (marked
``resumed`` in the table: its wall-clock then counts a second compile), and a run directory where
nothing was measured yet (at most a config, of any run, and empty logs) is trained. A run directory
that holds anything else of another config, or results but no checkpoint, is an error before anything
trains; ``--force`` retrains every run from scratch.

Compilation (tens of seconds per run, more with a tree) can be taken off the runs' wall-clock:
``--compile-cache DIR`` keeps compiled functions in JAX's persistent compilation cache, and
``--precompile N`` compiles the runs ahead in N child processes (CPU work) while the runs train one
after another on the device; each run then loads its functions from the cache (tracing still runs).
The children's compile seconds are kept in ``<run>/compile.json`` and in the table; the runs'
wall-clock then counts tracing and cache loads, not compilation.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

from _common import Precompiler  # noqa: E402

from stmax_mjx import checkpoint, config, runs, train, variance  # noqa: E402
from stmax_mjx.tree import TreeShape  # noqa: E402


def curve(run_dir: pathlib.Path, mode: str = "mean") -> dict[str, list[float]]:
    """Evaluation curve of a run: env steps, task steps (env steps plus the tree's), wall time, mean
    and std over seeds of the per-seed means."""
    cfg = train.load_run_config(run_dir)
    rows = [r for r in train.read_metrics(run_dir) if r["kind"] == "eval" and r["mode"] == mode]
    per_seed = np.array([r["per_seed_mean"] for r in rows]) if rows else np.zeros((0, 0))
    return {
        "env_steps": [r["env_steps"] for r in rows],
        "task_steps": [runs.task_steps(r, cfg) for r in rows],
        "time": [r["time"] for r in rows],
        "mean": per_seed.mean(1).tolist() if rows else [],
        "std": per_seed.std(1).tolist() if rows else [],
        "per_seed": per_seed.tolist(),
    }


def last_train(run_dir: pathlib.Path, key: str) -> float | None:
    """The last training row's ``key`` (e.g. ``distill_loss``), or None where no row logs it."""
    rows = [r for r in train.read_metrics(run_dir) if r["kind"] == "train" and r.get(key) is not None]
    return float(rows[-1][key]) if rows else None


# The three views of a budget: env steps (decisions), task steps (compute) and wall-clock seconds.
VIEWS = {"env_steps": "env steps", "task_steps": "task steps", "time": "s"}


def at_budget(c: dict[str, list[float]], budget: float, axis: str = "env_steps"
              ) -> tuple[float, float] | None:
    """(mean, std) of the last evaluation at or before ``budget`` on ``axis`` (`VIEWS`); None
    where the run has no evaluation that early or ended before ``budget``."""
    xs = c.get(axis) or []
    idx = [i for i, s in enumerate(xs) if s <= budget]
    if not idx or xs[-1] < budget:
        return None
    return c["mean"][idx[-1]], c["std"][idx[-1]]


def run_name(cfg: config.Config, tag: str = "") -> str:
    name = f"{cfg.task}-depth{cfg.tree.depth}"
    if cfg.tree.depth and cfg.tree.variant == "E":
        name += "-E"
    if cfg.tree.depth and cfg.tree.estimator != "snis":
        name += f"-{cfg.tree.estimator}"
    if cfg.tree.depth and cfg.tree.distill_coef:
        name += f"-distill{cfg.tree.distill_coef:g}"
    return f"{name}-{tag}" if tag else name


def task_steps_per_decision(cfg: config.Config, summary: dict | None = None) -> int:
    """Task steps one training decision cost: as the run's summary says, else (runs that predate
    that field) the tree's edges plus the executed step."""
    if summary and summary.get("task_steps_per_decision"):
        return int(summary["task_steps_per_decision"])
    t = cfg.tree
    if not t.depth:
        return 1
    return 1 + TreeShape(t.shape_branching(), t.behaviour, t.max_width).edges


_UNMEASURED = {"config.yaml", "metrics.jsonl", "checkpoints"}  # what a run writes before its first result


def nothing_measured(run_dir: pathlib.Path) -> bool:
    """Whether ``run_dir`` holds no result: at most the config, an empty metrics log and an empty
    checkpoint folder, which a run killed before its first iteration leaves (whatever its config)."""
    if not run_dir.is_dir() or not {p.name for p in run_dir.iterdir()} <= _UNMEASURED:
        return False
    ckpts = run_dir / "checkpoints"
    if ckpts.exists() and (not ckpts.is_dir() or any(ckpts.iterdir())):
        return False
    try:
        return not train.read_metrics(run_dir)
    except (ValueError, OSError):  # an unreadable log is kept for the user to look at
        return False


def plan(cfg: config.Config, run_dir: pathlib.Path, force: bool, restart_cut: bool = False) -> str:
    """What to do with ``run_dir`` for ``cfg``: ``"train"`` (new, nothing measured yet, or
    ``force``; with ``restart_cut`` also a run of ``cfg`` cut short before its first checkpoint,
    which cannot resume), ``"reuse"`` (complete) or ``"resume"`` (cut short after a checkpoint).
    Raises ValueError, naming the directory, where going on would lose results or mix configs."""
    if force or not run_dir.exists() or nothing_measured(run_dir):
        return "train"
    try:
        held = config.dump(train.load_run_config(run_dir))
    except (train.RunError, config.ConfigError, OSError) as e:
        raise ValueError(f"{run_dir} exists but is not a readable run ({e}); "
                         "choose another --out or pass --force to retrain it") from None
    if held != config.dump(cfg):
        raise ValueError(f"{run_dir} holds a run with another config than this command's; "
                         "choose another --out or pass --force to retrain it")
    if (run_dir / "summary.json").is_file():
        return "reuse"
    if not train.read_metrics(run_dir):
        return "train"
    try:
        checkpoint.find(run_dir / "checkpoints")
    except checkpoint.CheckpointError:
        if restart_cut:
            return "train"
        raise ValueError(f"{run_dir} holds a run cut short before its first checkpoint; tabulate it "
                         "with --report, or pass --force to retrain it") from None
    return "resume"


def partial_summary(run_dir: pathlib.Path, cfg: config.Config) -> dict:
    """What ``summary.json`` would say, from ``metrics.jsonl``, for a run cut short."""
    rows = [r for r in train.read_metrics(run_dir) if r["kind"] == "train"]
    steady = [r["sps"] for r in rows[1:]]
    return {
        "task": cfg.task, "iterations": rows[-1]["iteration"] if rows else 0,
        "env_steps_per_seed": rows[-1]["env_steps"] if rows else 0, "num_seeds": cfg.train.num_seeds,
        "wall_time_s": rows[-1]["time"] if rows else 0.0,
        # harmonic mean of the per-iteration rates = total steps / total time
        "steps_per_s": len(steady) / sum(1 / s for s in steady) if steady else None,
        "device": "?", "peak_device_bytes": None, "complete": False,
    }


def result(run_dir: pathlib.Path, budgets: dict[str, list[float]]) -> dict:
    """A run's row of the table; ``budgets``: ``{axis: [budget, ...]}`` over `VIEWS`."""
    cfg = train.load_run_config(run_dir)
    path = run_dir / "summary.json"
    summary = json.loads(path.read_text()) if path.is_file() else partial_summary(run_dir, cfg)
    c = curve(run_dir)
    compiled, resumed = run_dir / "compile.json", run_dir / "resumed.json"
    return {"compile": json.loads(compiled.read_text()) if compiled.is_file() else None,
            "resumed_from": json.loads(resumed.read_text()) if resumed.is_file() else [],
            "task": cfg.task, "depth": cfg.tree.depth, "variant": cfg.tree.variant if cfg.tree.depth else "",
            "branching": list(cfg.tree.shape_branching()), "seeds": cfg.train.num_seeds,
            "task_steps_per_decision": task_steps_per_decision(cfg, summary), "run": run_dir.name,
            "estimator": cfg.tree.estimator if cfg.tree.depth else "",
            "distill_coef": cfg.tree.distill_coef if cfg.tree.depth else 0.0,
            "distill_loss": last_train(run_dir, "distill_loss"),
            "summary": summary, "curve": c, "curve_sample": curve(run_dir, "sample"),
            "curve_proposal": curve(run_dir, "proposal"),
            "budgets": {f"{axis}:{b:g}": at_budget(c, b, axis)
                        for axis, values in budgets.items() for b in values}}


def plots(results: list[dict], out: pathlib.Path) -> list[pathlib.Path]:
    from stmax_mjx import plot

    written = []
    for task in dict.fromkeys(r["task"] for r in results):
        dirs = [out / r["run"] for r in results if r["task"] == task and r["curve"]["mean"]]
        if not dirs:
            continue
        for x in plot.X_AXES:
            written.append(plot.plot_runs(dirs, out / f"learning-{task}-{x}.png", x=x,
                                          title=f"{task}: deterministic eval return"))
    return written


def configs(args: argparse.Namespace) -> list[config.Config]:
    """The config of every (task, depth) run that ``args`` (the parsed command line) names, in
    order. Raises ValueError or ConfigError."""
    depths = [int(d) for d in args.depths.split(",")]
    widths = [int(b) for b in args.branching.split(",") if b]
    if widths and max(depths) > len(widths):
        raise ValueError(f"--branching {args.branching} has fewer widths than depth {max(depths)}")
    return [config.load(task, overrides=[f"tree.depth={depth}", f"train.num_seeds={args.seeds}",
                                         *([f"tree.branching={widths[:depth]}"] if widths and depth else []),
                                         *args.set,
                                         *([f"train.total_env_steps={args.steps}"] if args.steps else [])],
                        preset=args.preset)
            for task in args.tasks for depth in depths]


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("tasks", nargs="*")
    p.add_argument("--depths", default="0", help="comma-separated tree depths")
    p.add_argument("--branching", default="",
                   help="comma-separated tree widths K,b_2,...; each depth d takes the first d "
                        "(default: the config's tree.branching)")
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--steps", type=int, help="env steps per seed (default: the task's config)")
    p.add_argument("--budgets", default="", help="comma-separated env-step budgets for the table")
    p.add_argument("--task-budgets", default="",
                   help="comma-separated task-step budgets (env steps plus the tree's: equal compute)")
    p.add_argument("--time-budgets", default="", help="comma-separated wall-clock budgets (seconds)")
    p.add_argument("--preset", default="gpu", choices=["cpu", "gpu", "none"])
    p.add_argument("--set", nargs="+", action="extend", default=[], metavar="KEY=VALUE")
    p.add_argument("--out", default="benchmarks/results/learning")
    p.add_argument("--force", action="store_true", help="retrain runs that already exist")
    p.add_argument("--tag", default="", help="suffix of the run directories' names (<task>-depth<d>-TAG)")
    p.add_argument("--report", action="store_true",
                   help="train nothing: table and plots of the run directories in --out")
    p.add_argument("--compile-cache", metavar="DIR", help="JAX persistent compilation cache directory")
    p.add_argument("--precompile", type=int, default=0, metavar="N",
                   help="compile the runs ahead in N child processes (needs --compile-cache)")
    p.add_argument("--compile-only", action="store_true",
                   help="with --precompile: fill the cache for the runs, train nothing")
    p.add_argument("--compile-config", metavar="FILE", help=argparse.SUPPRESS)  # child of --precompile
    return p


def main(argv: list[str] | None = None) -> int:
    from stmax_mjx import runtime

    runtime.setup()  # before anything is lowered (see stmax_mjx/runtime.py)
    p = parser()
    args = p.parse_args(argv)
    if args.precompile and not args.compile_cache:
        p.error("--precompile needs --compile-cache DIR")
    if args.compile_only and not args.precompile:
        p.error("--compile-only needs --precompile N")
    if args.compile_cache:
        train.enable_compile_cache(args.compile_cache)
    if args.compile_config:  # a --precompile child: compile one run's functions, print the seconds
        cfg = config.from_dict(config.read_yaml(args.compile_config))
        print(json.dumps({"compile_s": train.Trainer.for_config(cfg).compile()}))
        return 0
    out = pathlib.Path(args.out)
    budgets = {axis: [float(b) for b in text.split(",") if b]
               for axis, text in (("env_steps", args.budgets), ("task_steps", args.task_budgets),
                                  ("time", args.time_budgets))}
    if args.report:
        if not out.is_dir():
            p.error(f"--out {out} does not exist")
        dirs = sorted(d for d in out.iterdir() if (d / "config.yaml").is_file())
        if args.tasks:
            dirs = [d for d in dirs if train.load_run_config(d).task in args.tasks]
        if not dirs:
            p.error(f"no run directories in {out}")
        results = [result(d, budgets) for d in dirs]
        (out / "learning.json").write_text(json.dumps(results, indent=2))
    else:
        if not args.tasks:
            p.error("name at least one task (or pass --report)")
        try:
            cfgs = configs(args)
        except (ValueError, config.ConfigError) as e:  # every config is checked before any training
            p.error(str(e))
        runs = [(cfg, out / run_name(cfg, args.tag)) for cfg in cfgs]
        try:  # every run directory is checked before any training too
            actions = [plan(cfg, d, args.force) for cfg, d in runs]
        except ValueError as e:
            p.error(str(e))
        out.mkdir(parents=True, exist_ok=True)
        todo = [i for i, a in enumerate(actions) if a != "reuse"]
        pre = precompiler([runs[i][0] for i in todo], args) if args.precompile else None
        if args.compile_only:
            for j, i in enumerate(todo):
                print(f"[learning] precompiled {runs[i][1].name}: {pre.wait(j)}", file=sys.stderr)
            return 0
        results = []
        try:
            for i, (cfg, run_dir) in enumerate(runs):
                if i not in todo:
                    print(f"[learning] reusing {run_dir}", file=sys.stderr)
                else:
                    compiled = pre.wait(todo.index(i)) if pre else None
                    if compiled:
                        print(f"[learning] precompiled {run_dir.name}: {compiled}", file=sys.stderr)
                    print(f"[learning] {cfg.task} depth {cfg.tree.depth}: {args.seeds} seeds x "
                          f"{cfg.num_iterations * cfg.batch_size} env steps -> {run_dir}", file=sys.stderr)
                    if actions[i] == "resume":
                        start = checkpoint.read_meta(checkpoint.find(run_dir / "checkpoints"))["iteration"]
                        print(f"[learning] resuming {run_dir} from iteration {start}", file=sys.stderr)
                        path = run_dir / "resumed.json"
                        held = json.loads(path.read_text()) if path.is_file() else []
                        path.write_text(json.dumps([*held, int(start)]))
                        train.train(cfg, run_dir, progress=True, resume=True, hooks=variance.hooks(cfg))
                    else:
                        train.train(cfg, run_dir, force=True, progress=True, hooks=variance.hooks(cfg))
                    if compiled and "error" not in compiled:
                        (run_dir / "compile.json").write_text(json.dumps(compiled, indent=2))
                results.append(result(run_dir, budgets))
                (out / "learning.json").write_text(json.dumps(results, indent=2))  # after every run
        finally:
            if pre:
                pre.close()
    print_table(results, budgets)
    for path in plots(results, out):
        print(f"[learning] wrote {path}", file=sys.stderr)
    return 0


def precompiler(cfgs: list[config.Config], args: argparse.Namespace) -> Precompiler:
    """Children of this script that compile ``cfgs`` (one each) into ``--compile-cache``."""
    cache = pathlib.Path(args.compile_cache)
    commands = []
    for cfg in cfgs:
        path = cache / f"learning-{run_name(cfg)}.yaml"
        path.write_text(config.dump(cfg))
        commands.append([sys.executable, __file__, "--compile-config", str(path),
                         "--compile-cache", str(cache)])
    return Precompiler(commands, args.precompile)


def _budget_title(axis: str, b: float) -> str:
    return f"@{b:g} s" if axis == "time" else f"@{b / 1e6:g}M {VIEWS[axis]}"


def print_table(results: list[dict], budgets: dict[str, list[float]]) -> None:
    cols = [(axis, b) for axis, values in (budgets or {}).items() for b in values]
    head = ["task", "depth", "variant", "distill", "seeds", "env steps", "task steps", "final return",
            *[_budget_title(a, b) for a, b in cols], "final sample", "final proposal (tree-free)",
            "task steps / decision", "steps/s", "wall s",
            "compile s", "peak MiB", "device"]
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    for r in results:
        s, c = r["summary"], r["curve"]
        final = f"{c['mean'][-1]:.1f} ± {c['std'][-1]:.1f}" if c["mean"] else "-"
        steps = (f"{s['env_steps_per_seed']:.3g}" + ("" if s.get("complete", True) else " (partial)")
                 + (" (resumed)" if r.get("resumed_from") else ""))
        task = c["task_steps"][-1] if c.get("task_steps") else None
        cells = [r["task"], str(r["depth"]), r["variant"] or "-", f"{r.get('distill_coef') or 0:g}",
                 str(r["seeds"]), steps, f"{task:.3g}" if task else "-", final]
        for a, b in cols:
            v = r["budgets"].get(f"{a}:{b:g}")
            cells.append(f"{v[0]:.1f} ± {v[1]:.1f}" if v else "-")
        alone = (r.get("curve_proposal") or {}) if r["depth"] else c  # depth 0: the proposal is the policy
        for cv in (r.get("curve_sample") or {}, alone):
            cells.append(f"{cv['mean'][-1]:.1f} ± {cv['std'][-1]:.1f}" if cv.get("mean") else "-")
        mem = s.get("peak_device_bytes")
        comp = (r.get("compile") or {}).get("compile_s")
        cells += [str(r["task_steps_per_decision"]),
                  f"{s['steps_per_s']:.3g}" if s.get("steps_per_s") else "-", f"{s['wall_time_s']:.0f}",
                  f"{sum(comp.values()):.0f}" if comp else "-",
                  f"{mem / 2**20:.0f}" if mem else "-", s.get("device", "?")]
        print("| " + " | ".join(cells) + " |")


if __name__ == "__main__":
    sys.exit(main())
