"""The ratio study: how PPO's ratio is clipped (``ppo.ratio_clip``) and which critic scores the
leaves in the update (``tree.update_leaf``), by estimator, at depth 2 (docs/algorithm.md, "The loss").

    python benchmarks/ratio_study.py --plan --out DIR        # print the stmax train commands
    python benchmarks/ratio_study.py --run --out DIR --parallel 2   # train them (resumes in DIR)
    python benchmarks/ratio_study.py --report --out DIR      # table and DIR/ratio.json

Each arm is one ``stmax train TASK --preset cpu --seeds 5`` run of the task's config at depth 2 with
``tree.estimator``, ``ppo.ratio_clip`` and ``tree.update_leaf`` set, into ``DIR/<task>-<arm>/``, for
`STEPS` env steps per seed (``--steps N`` sets one for every task), evaluated every `EVAL_EVERY`
iterations. The arms are estimator exact x ratio_clip {parts,
joint} x update_leaf {current, acting}, and estimator snis x update_leaf {current, acting}: snis has
one log-probability part, so its ``joint`` arm would train bit for bit like ``parts`` and is left
out (``--all`` prints it too). The commands are independent: run them in any order, on any machine.

``--run`` trains the plan's runs, ``--parallel N`` side by side (each a ``stmax train`` process; its
output in ``DIR/logs/``): a complete run is kept, a run cut after a checkpoint resumes from it, a run
directory with nothing measured yet is trained again, and anything else stops the study with the
directory named; a run evaluated at the budget counts as done, whatever its own budget (nothing
before a budget's end depends on it: the learning rate and coefficients are constant).
``--report`` compares, per task and estimator, every arm's deterministic evaluation return at the
budget (per seed: the mean over the evaluation's episodes) with the defaults' arm
(``parts``, ``current``): IQM with its 95% stratified-bootstrap interval and the probability of
improvement, both from `rliable`. Every arm has the same tree, so equal env steps are equal task
steps.
"""

from __future__ import annotations

import argparse
import itertools
import json
import pathlib
import shlex
import subprocess
import sys
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]

TASKS = ("cartpole-swingup", "pendulum-swingup")
ESTIMATORS = ("exact", "snis")
RATIO_CLIPS = ("parts", "joint")
UPDATE_LEAVES = ("current", "acting")
# env steps per seed and the evaluation period (iterations of 2048 env steps): cartpole's CPU
# learning budget at depth 2 (docs/learning.md), and pendulum's at 120 iterations, where its CPU
# learning run at depth 2 is still climbing (368.6 of the 627.9 it reaches at 573,440)
STEPS = {"cartpole-swingup": 163_840, "pendulum-swingup": 245_760}
EVAL_EVERY = {"cartpole-swingup": 10, "pendulum-swingup": 30}
DEFAULTS = ("parts", "current")  # config.py's ppo.ratio_clip and tree.update_leaf


def arms(all_arms: bool = False) -> list[dict[str, str]]:
    """``{estimator, ratio_clip, update_leaf}`` of each arm (snis's joint arms only with all_arms)."""
    out = []
    for est, clip, leaf in itertools.product(ESTIMATORS, RATIO_CLIPS, UPDATE_LEAVES):
        if est == "snis" and clip == "joint" and not all_arms:
            continue  # one part: joint is parts
        out.append({"estimator": est, "ratio_clip": clip, "update_leaf": leaf})
    return out


def arm_name(arm: dict[str, str]) -> str:
    return f"depth2-{arm['estimator']}-{arm['ratio_clip']}-{arm['update_leaf']}"


def commands(out: str, seeds: int = 5, branching: str = "8,2", tasks: tuple[str, ...] = TASKS,
             all_arms: bool = False, steps: int | None = None) -> list[list[str]]:
    """The study's ``stmax train`` argument lists, task by task, arm by arm."""
    cmds = []
    for task in tasks:
        every = EVAL_EVERY.get(task, 20)
        for arm in arms(all_arms):
            cmds.append(["stmax", "train", task, "--preset", "cpu", "--seeds", str(seeds),
                         "--no-progress", "--out", str(run_dir(out, task, arm)),
                         "--set", "tree.depth=2", f"tree.branching=[{branching}]",
                         f"tree.estimator={arm['estimator']}", f"ppo.ratio_clip={arm['ratio_clip']}",
                         f"tree.update_leaf={arm['update_leaf']}",
                         f"train.total_env_steps={steps or STEPS.get(task, 1_000_000)}",
                         f"eval.every={every}", f"train.checkpoint_every={every}"])
    return cmds


def run_dir(out: str | pathlib.Path, task: str, arm: dict[str, str]) -> pathlib.Path:
    return pathlib.Path(str(out).rstrip("/")) / f"{task}-{arm_name(arm)}"


def budget(cmd: list[str]) -> int:
    """The env steps per seed that a plan command trains for."""
    return int(next(a for a in cmd if a.startswith("train.total_env_steps=")).split("=")[1])


def _state(d: pathlib.Path, steps: int) -> str:
    """``done`` (complete, or evaluated at ``steps`` env steps or later: a run of a longer budget
    holds the study's run, the iterations before a budget's end not depending on it),
    ``resume`` (cut after a checkpoint), ``train`` (nothing measured yet)."""
    import learning

    from stmax_mjx import checkpoint

    summary = d / "summary.json"
    if summary.is_file() and json.loads(summary.read_text()).get("complete"):
        return "done"
    if (d / "config.yaml").is_file() and max(learning.curve(d)["env_steps"], default=0) >= steps:
        return "done"
    if checkpoint.list_checkpoints(d / "checkpoints"):
        return "resume"
    if not d.exists() or learning.nothing_measured(d):
        return "train"
    raise SystemExit(f"ratio_study: {d} holds results but no checkpoint to resume from; move it away")


def run(cmds: list[list[str]], parallel: int) -> int:
    """Train ``cmds`` (the plan's), ``parallel`` at a time; returns the number that failed."""
    todo = []
    for c in cmds:
        d = pathlib.Path(c[c.index("--out") + 1])
        state = _state(d, budget(c))
        if state == "done":
            print(f"[ratio] kept (evaluated at its budget): {d}", flush=True)
            continue
        py = [sys.executable, "-m", "stmax_mjx.cli"]
        argv = ([*py, "train", "--resume", str(d), "--no-progress"] if state == "resume"
                else [*py, *c[1:], *(["--force"] if d.exists() else [])])
        todo.append((d, argv, state))
    running: list[tuple[subprocess.Popen, pathlib.Path, float]] = []
    failed = 0
    t0 = time.time()
    while todo or running:
        while todo and len(running) < parallel:
            d, argv, state = todo.pop(0)
            logs = d.parent / "logs"
            logs.mkdir(parents=True, exist_ok=True)
            print(f"[ratio {time.time() - t0:6.0f} s] {'resume' if state == 'resume' else 'train'}: "
                  f"{d.name}", flush=True)
            with open(logs / f"{d.name}.log", "a") as log:  # the child keeps the file
                running.append((subprocess.Popen(argv, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT),
                                d, time.time()))
        time.sleep(2)
        for item in list(running):
            proc, d, started = item
            if proc.poll() is None:
                continue
            running.remove(item)
            ok = proc.returncode == 0
            failed += not ok
            print(f"[ratio {time.time() - t0:6.0f} s] {'done' if ok else 'FAILED'}: {d.name} "
                  f"({time.time() - started:.0f} s{'' if ok else f'; see {d.parent}/logs/{d.name}.log'})",
                  flush=True)
    return failed


def report(out: pathlib.Path, tasks: tuple[str, ...], all_arms: bool, reps: int,
           steps: int | None = None) -> dict:
    """Per task: every arm's deterministic return per seed at the budget (``steps``, else `STEPS`:
    its last evaluation at or before it, where it got that far), its IQM [95% CI], and against the
    defaults' arm of its estimator the probability of improvement [95% CI] (rliable)."""
    import learning
    from compute_study import improvement, interval, per_seed_at

    doc: dict = {"evaluation": "deterministic (mode mean), at the budget, per seed", "tasks": {}}
    devices: set[str] = set()
    for task in tasks:
        rows = []
        scores = {}
        for arm in arms(all_arms):
            d = run_dir(out, task, arm)
            if not (d / "config.yaml").is_file():
                continue
            at = steps or STEPS.get(task)
            s = per_seed_at(d) if at is None else per_seed_at(d, "env_steps", at)
            if s is None:
                continue
            c = learning.curve(d)
            i = max(j for j, x in enumerate(c["env_steps"]) if at is None or x <= at)
            scores[arm_name(arm)] = s
            summary = json.loads((d / "summary.json").read_text()) if (d / "summary.json").is_file() else {}
            devices.add(str(summary.get("device", "cpu")))
            rows.append({"arm": arm_name(arm), **arm, "seeds": len(s), "env_steps": c["env_steps"][i],
                         "task_steps": c["task_steps"][i], "seconds": c["time"][i],
                         "trained_env_steps": c["env_steps"][-1],
                         "complete": bool(summary.get("complete")),
                         "per_seed": s.tolist(), "iqm": interval({"a": s}, reps)["a"]})
        for row in rows:
            base = arm_name({"estimator": row["estimator"], "ratio_clip": DEFAULTS[0],
                             "update_leaf": DEFAULTS[1]})
            if row["arm"] == base or base not in scores or len(scores[base]) != row["seeds"]:
                continue
            s, b = scores[row["arm"]], scores[base]
            iq = interval({"arm": s, "base": b}, reps)
            row["vs_defaults"] = {"arm": base, "p_improvement": improvement(s, b, reps),
                                  "separated": bool(iq["arm"][1] > iq["base"][2]
                                                    or iq["arm"][2] < iq["base"][1])}
        doc["tasks"][task] = rows
    doc["trained_on"] = sorted(devices)
    return doc


def format_report(doc: dict) -> str:
    lines = []
    for task, rows in doc["tasks"].items():
        lines += [f"### {task} (deterministic evaluation at the budget)", "",
                  "| estimator | ratio_clip | update_leaf | seeds | env steps | IQM [95% CI] | "
                  "P(arm > parts, current) [95% CI] |", "|---|---|---|---|---|---|---|"]
        for r in rows:
            iq, v = r["iqm"], r.get("vs_defaults")
            vs = "defaults" if v is None else (
                f"{v['p_improvement'][0]:.2f} [{v['p_improvement'][1]:.2f}, {v['p_improvement'][2]:.2f}]"
                + ("" if v["separated"] else "; not separated"))
            lines.append(f"| {r['estimator']} | {r['ratio_clip']} | {r['update_leaf']} | {r['seeds']} | "
                         f"{r['env_steps']:.3g} | "
                         f"{iq[0]:.1f} [{iq[1]:.1f}, {iq[2]:.1f}] | {vs} |")
        lines.append("")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    what = p.add_mutually_exclusive_group()
    what.add_argument("--plan", action="store_true", help="print the study's commands (the default)")
    what.add_argument("--run", action="store_true", help="train the plan's runs (resumes in --out)")
    what.add_argument("--report", action="store_true", help="compare the arms in --out (rliable)")
    p.add_argument("--out", default="benchmarks/results/ratio", help="folder of the run directories")
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--branching", default="8,2", help="K,b_2 of the depth-2 tree (default 8,2)")
    p.add_argument("--tasks", nargs="+", default=list(TASKS))
    p.add_argument("--steps", type=int, help="env steps per seed for every task (default: STEPS)")
    p.add_argument("--all", action="store_true", help="also snis's joint arms (same as parts)")
    p.add_argument("--parallel", type=int, default=1, metavar="N", help="with --run: runs side by side")
    p.add_argument("--reps", type=int, default=2000, help="with --report: bootstrap resamples")
    args = p.parse_args(argv)
    if args.parallel < 1:
        p.error(f"--parallel: must be >= 1, got {args.parallel}")
    if args.steps is not None and args.steps < 1:
        p.error(f"--steps: must be >= 1, got {args.steps}")
    cmds = commands(args.out, args.seeds, args.branching, tuple(args.tasks), args.all, args.steps)
    sys.path[:0] = [str(ROOT), str(ROOT / "benchmarks")]  # learning, compute_study, stmax_mjx
    if args.report:
        out = pathlib.Path(args.out)
        if not out.is_dir():
            p.error(f"--out {out} does not exist")
        from _common import header

        doc = {**header(argv), **report(out, tuple(args.tasks), args.all, args.reps, args.steps)}
        (out / "ratio.json").write_text(json.dumps(doc, indent=2))
        print(format_report(doc))
        return 0
    if args.run:
        failed = run(cmds, args.parallel)
        print(f"[ratio] {len(cmds) - failed} of {len(cmds)} runs complete" if not failed
              else f"[ratio] {failed} runs FAILED (logs in {args.out}/logs)")
        return 1 if failed else 0
    print(f"# ratio study: {len(cmds)} runs ({len(args.tasks)} tasks x {len(cmds) // len(args.tasks)} "
          f"arms), {args.seeds} seeds each, CPU preset, depth 2, branching [{args.branching}]")
    for c in cmds:
        print(shlex.join(c))
    return 0


if __name__ == "__main__":
    sys.exit(main())
