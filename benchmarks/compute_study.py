"""Equal-compute study: does training with the tree, or planning with it at evaluation, beat PPO?

    python benchmarks/compute_study.py cartpole-swingup --out DIR [--seeds 10] [--plan]
    python benchmarks/compute_study.py cartpole-swingup --out DIR --arms ppo,tree-m1
    python benchmarks/compute_study.py --report --out DIR [--json FILE]

Arms of a task (every arm ``--seeds`` vmapped seeds, the CPU preset unless ``--preset``; `ARMS`
names each task's tree shape and edge steps):

    ppo          depth 0 (PPO), 64 envs, the task's budget B env steps                 (equal env steps)
    ppo-wide     depth 0 with 64 x S envs and B x S env steps, S tree-m's task steps per env step:
                 the same iterations and updates as the tree arms, and tree-m's task steps
    ppo-wide1    the same with S1, tree-m1's task steps per env step: tree-m1's task steps
    tree-m1      the task's tree shape with one control step per edge, B env steps
    tree-m       the same shape with the task's edge steps m, B env steps
    tree-random  tree-m with beta fixed at 0.001 (a near-uniform choice among the candidates; its
                 deterministic evaluation, mode mean, executes the plain average of the candidates)
    ppo+tree     the ppo arm's final parameters planning with tree-m's shape at evaluation only (the
                 run's actor as proposal, its critic as leaf, beta 1; no training of its own)

Each trained arm is one run directory ``DIR/<task>-<arm>/`` (resumable: an arm cut short goes on
from its checkpoint when the command runs again, a complete one is reused; ``--force`` retrains);
``ppo+tree`` evaluates after the training arms and caches its returns in
``DIR/<task>-ppo+tree.json``. ``--plan`` prints the arms, their env steps, task steps and commands,
and trains nothing.

``--report`` reads every arm in DIR and compares each with PPO at equal env steps (the ppo arm) and
at equal task steps (ppo-wide's evaluation at the arm's task-step budget: its final one for tree-m
and tree-random; tree-m1 against ppo-wide1's final one, or where DIR has no ppo-wide1, against
ppo-wide's after the same task steps, i.e. after fewer iterations; with ``--wall-clock``
also at the arm's training seconds, where every arm trained alone on one device), per task: the
interquartile mean over seeds of the final deterministic evaluation return with a 95% stratified
bootstrap interval, and the probability of improvement P(arm > PPO) with its interval, both from
`rliable`. A comparison whose intervals overlap is marked as not separated. A second table does
the same with the stochastic evaluations (mode ``sample``: actions drawn from the policy) of the
trained arms; ``tree-random``'s sample mode draws one of its candidates near-uniformly.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
from typing import Any

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

import learning  # noqa: E402

from stmax_mjx import checkpoint, config, runs, train  # noqa: E402

# Per task: env-step budget B, the tree shape and its edge steps.
ARMS: dict[str, dict[str, Any]] = {
    "cartpole-swingup": {"budget": 163_840, "branching": [8], "edge_steps": 4},
    "pendulum-swingup": {"budget": 204_800, "branching": [8], "edge_steps": 4},
    "cheetah-run": {"budget": 122_880, "branching": [16], "edge_steps": 2},
    "walker-walk": {"budget": 40_960, "branching": [16], "edge_steps": 2},
}
TRAINED = ("ppo", "ppo-wide", "ppo-wide1", "tree-m1", "tree-m", "tree-random")
WIDE = ("ppo-wide", "ppo-wide1")  # PPO given a tree arm's task steps
ARM_NAMES = (*TRAINED, "ppo+tree")
EVAL_EVERY = 10  # iterations between evaluations (a multiple of the CPU preset's iterations_per_call)


def shape_overrides(task: str, edge_steps: int) -> list[str]:
    a = ARMS[task]
    b = a["branching"]
    return [f"tree.depth={len(b)}", f"tree.branching=[{','.join(map(str, b))}]",
            f"tree.edge_steps={edge_steps}"]


def arm_config(task: str, arm: str, seeds: int, preset: str, extra: list[str],
               budget: int | None = None) -> config.Config:
    """The config of a trained arm (`TRAINED`); ``extra``: overrides of every arm (the arm's own
    keys win); ``budget``: B instead of the task's."""
    a = {**ARMS[task], **({"budget": budget} if budget else {})}
    common = [*extra, f"train.num_seeds={seeds}", f"eval.every={EVAL_EVERY}",
              f"train.checkpoint_every={EVAL_EVERY}"]
    if arm == "ppo":
        over = [f"train.total_env_steps={a['budget']}"]
    elif arm in WIDE:
        base = config.load(task, overrides=extra, preset=preset)
        tree = "tree-m" if arm == "ppo-wide" else "tree-m1"
        s = runs.task_steps_per_env_step(arm_config(task, tree, seeds, preset, extra, budget))
        over = [f"env.num_envs={base.env.num_envs * s}", f"train.total_env_steps={a['budget'] * s}"]
    elif arm == "tree-m1":
        over = [*shape_overrides(task, 1), f"train.total_env_steps={a['budget']}"]
    elif arm == "tree-m":
        over = [*shape_overrides(task, a["edge_steps"]), f"train.total_env_steps={a['budget']}"]
    elif arm == "tree-random":
        over = [*shape_overrides(task, a["edge_steps"]), f"train.total_env_steps={a['budget']}",
                "tree.beta_init=0.001", "tree.learn_beta=false"]
    else:
        raise ValueError(f"unknown trained arm {arm!r}; arms: {', '.join(TRAINED)}")
    return config.load(task, overrides=[*common, *over], preset=preset)


def run_dir(out: pathlib.Path, task: str, arm: str) -> pathlib.Path:
    return out / f"{task}-{arm}"


# -- scores ------------------------------------------------------------------------------------------


def per_seed_at(d: pathlib.Path, axis: str | None = None, budget: float | None = None,
                mode: str = "mean") -> np.ndarray | None:
    """Per-seed evaluation returns (``mode`` mean: deterministic, sample: stochastic) of run ``d``:
    its final evaluation, or with ``axis``/``budget`` the last at or before ``budget`` on ``axis``
    (`learning.VIEWS`); None where the run has not reached it."""
    c = learning.curve(d, mode)
    if not c["mean"]:
        return None
    if axis is None:
        return np.asarray(c["per_seed"][-1], np.float64)
    xs = c[axis]
    idx = [i for i, x in enumerate(xs) if x <= budget]
    if not idx or xs[-1] < budget:
        return None
    return np.asarray(c["per_seed"][idx[-1]], np.float64)


def tree_at_eval_scores(out: pathlib.Path, task: str, episodes: int) -> np.ndarray | None:
    """The ppo arm's final checkpoint, every seed, planning with tree-m's shape (beta 1): the
    mean deterministic return over ``episodes`` episodes per seed, cached in DIR. The cache is
    written after every seed (``"complete": false`` until the last), so a stopped evaluation goes
    on from the next seed; only a complete cache is returned as scores."""
    from stmax_mjx import evaluate

    cache = out / f"{task}-ppo+tree.json"
    held = json.loads(cache.read_text()) if cache.is_file() else {}
    if held.get("complete", True) and "per_seed" in held:
        return np.asarray(held["per_seed"], np.float64)
    d = run_dir(out, task, "ppo")
    if not (d / "summary.json").is_file() or not checkpoint.list_checkpoints(d / "checkpoints"):
        return None  # not trained, or its checkpoints not kept (a study packed without them)
    cfg = train.load_run_config(d)
    tree = [*shape_overrides(task, ARMS[task]["edge_steps"]), "tree.beta_init=1"]
    same = held.get("tree") == tree and held.get("episodes") == episodes
    scores = list(held.get("per_seed", [])) if same else []
    task_steps = evaluate.load_policy(d, tree=tree).model.task_steps_per_decision
    for i in range(len(scores), cfg.train.num_seeds):
        print(f"[study] {task} ppo+tree: seed {i + 1} of {cfg.train.num_seeds} "
              f"({episodes} episodes)", file=sys.stderr, flush=True)
        policy = evaluate.load_policy(d, seed_index=i, tree=tree)
        scores.append(evaluate.evaluate_mjx(policy, episodes, "mean")["return_mean"])
        cache.write_text(json.dumps({"per_seed": scores, "tree": tree, "episodes": episodes,
                                     "eval_task_steps_per_decision": task_steps,
                                     "complete": len(scores) == cfg.train.num_seeds}))
    return np.asarray(scores, np.float64)


def interval(scores: dict[str, np.ndarray], reps: int) -> dict[str, tuple[float, float, float]]:
    """IQM and its 95% stratified-bootstrap interval per arm (rliable, a fixed bootstrap seed: a
    report is reproducible); scores (seeds,)."""
    from rliable import library as rly
    from rliable import metrics

    data = {k: v[:, None] for k, v in scores.items()}
    point, ci = rly.get_interval_estimates(data, lambda s: np.array([metrics.aggregate_iqm(s)]),
                                           reps=reps, random_state=np.random.RandomState(0))
    return {k: (float(point[k][0]), float(ci[k][0, 0]), float(ci[k][1, 0])) for k in data}


def improvement(x: np.ndarray, y: np.ndarray, reps: int) -> tuple[float, float, float]:
    """P(X > Y) (ties count half) and its 95% bootstrap interval (rliable)."""
    from rliable import library as rly
    from rliable import metrics

    point, ci = rly.get_interval_estimates({"x,y": (x[:, None], y[:, None])},
                                           metrics.probability_of_improvement, reps=reps,
                                           random_state=np.random.RandomState(0))
    lo, hi = np.ravel(ci["x,y"])
    return float(point["x,y"]), float(lo), float(hi)


def report(out: pathlib.Path, episodes: int, reps: int, mode: str = "mean",
           wall_clock: bool = False) -> dict[str, Any]:
    """Every task's comparison table (see the module docstring) of the ``mode`` evaluations (mean:
    deterministic; sample: stochastic, the trained arms only); ``wall_clock``: also against
    ppo-wide's evaluation at the arm's training seconds (meaningful only where every arm trained
    alone on the same device)."""
    tasks = [t for t in ARMS if any(run_dir(out, t, a).is_dir() for a in TRAINED)]
    doc: dict[str, Any] = {"mode": mode, "tasks": {}}
    for task in tasks:
        ppo_dir, wide_dir = run_dir(out, task, "ppo"), run_dir(out, task, "ppo-wide")
        wide1 = run_dir(out, task, "ppo-wide1")  # tree-m1's PPO at equal task steps, where complete
        wide1 = wide1 if (wide1 / "summary.json").is_file() else wide_dir
        rows = []
        for arm in ARM_NAMES:
            d = run_dir(out, task, arm)
            if arm == "ppo+tree":
                if mode != "mean":
                    continue
                s = tree_at_eval_scores(out, task, episodes)
                c = learning.curve(ppo_dir) if ppo_dir.is_dir() else {"env_steps": [], "time": []}
                env_steps = c["env_steps"][-1] if c["env_steps"] else None
                task_steps = env_steps  # training's; planning costs at evaluation only
            else:
                if not (d / "config.yaml").is_file():
                    continue
                s = per_seed_at(d, mode=mode)
                c = learning.curve(d, mode)
                env_steps = c["env_steps"][-1] if c["env_steps"] else None
                task_steps = c["task_steps"][-1] if c["task_steps"] else None
            if s is None:
                continue
            seconds = c["time"][-1] if c["time"] else None
            row = {"arm": arm, "env_steps": env_steps, "task_steps": task_steps, "seconds": seconds,
                   "seeds": len(s), "per_seed": s.tolist()}
            base_env = (per_seed_at(ppo_dir, mode=mode)
                        if arm not in ("ppo", *WIDE) and ppo_dir.is_dir() else None)
            against = wide1 if arm == "tree-m1" else wide_dir
            base_task = (per_seed_at(against, "task_steps", task_steps, mode)
                         if arm not in ("ppo", *WIDE, "ppo+tree") and against.is_dir() else None)
            base_time = (per_seed_at(against, "time", seconds, mode)
                         if wall_clock and seconds is not None and base_task is not None else None)
            for view, base in (("env", base_env), ("task", base_task), ("time", base_time)):
                if base is None or len(base) != len(s):
                    continue
                iq = interval({"arm": s, "ppo": base}, reps)
                p = improvement(s, base, reps)
                separated = iq["arm"][1] > iq["ppo"][2] or iq["arm"][2] < iq["ppo"][1]
                row[f"vs_ppo_{view}"] = {"ppo_iqm": iq["ppo"], "p_improvement": p,
                                         "separated": bool(separated),
                                         **({"ppo_arm": against.name.removeprefix(f"{task}-")}
                                            if view != "env" else {})}
            row["iqm"] = interval({"arm": s}, reps)["arm"]
            rows.append(row)
        doc["tasks"][task] = rows
    return doc


def trained_on(out: pathlib.Path) -> dict[str, list[str]]:
    """Per task, the devices (summary.json) its complete arms trained on."""
    found: dict[str, set[str]] = {}
    for task in ARMS:
        for arm in TRAINED:
            f = run_dir(out, task, arm) / "summary.json"
            if f.is_file():
                found.setdefault(task, set()).add(str(json.loads(f.read_text()).get("device")))
    return {t: sorted(v) for t, v in found.items()}


def format_report(doc: dict[str, Any]) -> str:
    lines = []
    what = {"mean": "deterministic", "sample": "stochastic"}.get(doc.get("mode", "mean"), doc.get("mode"))
    for task, rows in doc["tasks"].items():
        views = ("env", "task", "time") if any("vs_ppo_time" in r for r in rows) else ("env", "task")
        lines += [f"### {task} ({what} evaluation)", "",
                  "| arm | seeds | env steps | task steps | IQM [95% CI] | "
                  "vs PPO, equal env steps: PPO IQM, P(arm > PPO) | vs PPO, equal task steps |"
                  + (" vs PPO, equal seconds |" if len(views) == 3 else ""),
                  "|---|---|---|---|---|---|---|" + ("---|" if len(views) == 3 else "")]
        for r in rows:
            iq = r["iqm"]
            cells = [r["arm"], str(r["seeds"]), f"{r['env_steps']:.3g}", f"{r['task_steps']:.3g}",
                     f"{iq[0]:.1f} [{iq[1]:.1f}, {iq[2]:.1f}]"]
            for view in views:
                v = r.get(f"vs_ppo_{view}")
                if v is None:
                    cells.append("-")
                    continue
                b, p = v["ppo_iqm"], v["p_improvement"]
                note = "" if v["separated"] else "; not separated"
                cells.append(f"{b[0]:.1f} [{b[1]:.1f}, {b[2]:.1f}], "
                             f"{p[0]:.2f} [{p[1]:.2f}, {p[2]:.2f}]{note}")
            lines.append("| " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("tasks", nargs="*", help=f"tasks among {', '.join(ARMS)}")
    p.add_argument("--out", type=pathlib.Path, required=True, help="study folder (one run per arm)")
    p.add_argument("--seeds", type=int, default=10)
    p.add_argument("--arms", default=",".join(ARM_NAMES),
                   help="comma-separated arms (ppo+tree: after training, needs the ppo arm)")
    p.add_argument("--preset", default="cpu", choices=["cpu", "gpu", "none"])
    p.add_argument("--set", nargs="+", action="extend", default=[], metavar="KEY=VALUE",
                   help="overrides of every arm (e.g. a smaller budget for a smoke test)")
    p.add_argument("--budget", type=int, help="env-step budget B of every task (default: the task's in ARMS)")
    p.add_argument("--plan", action="store_true", help="print the arms and commands, train nothing")
    p.add_argument("--force", action="store_true", help="retrain arms that exist")
    p.add_argument("--restart-cut", action="store_true",
                   help="train again an arm cut short before its first checkpoint (it cannot resume)")
    p.add_argument("--report", action="store_true", help="tabulate DIR, train nothing")
    p.add_argument("--episodes", type=int, default=16, help="episodes per seed of the ppo+tree arm")
    p.add_argument("--reps", type=int, default=2000, help="bootstrap replicates")
    p.add_argument("--json", type=pathlib.Path, help="with --report: write the figures here")
    p.add_argument("--wall-clock", action="store_true",
                   help="with --report: also compare at equal training seconds (only where every "
                        "arm trained alone on the same device, e.g. gpu_plan.py --parallel 1)")
    args = p.parse_args(argv)
    from stmax_mjx import runtime, variance

    runtime.setup()
    if args.report:
        if not args.out.is_dir():
            p.error(f"--out {args.out} does not exist")
        docs = {m: report(args.out, args.episodes, args.reps, m, args.wall_clock)
                for m in ("mean", "sample")}
        print("\n".join(format_report(d) for d in docs.values()))
        if args.json:
            from _common import header

            args.json.write_text(json.dumps({**header(argv), "trained_on": trained_on(args.out),
                                             "arms": ARMS, "modes": docs}, indent=2))
        return 0
    unknown = sorted(set(args.tasks) - set(ARMS))
    if not args.tasks or unknown:
        extra = f" (unknown: {', '.join(unknown)})" if unknown else ""
        p.error(f"name tasks among {', '.join(ARMS)}{extra}")
    arms = [a for a in args.arms.split(",") if a]
    bad = sorted(set(arms) - set(ARM_NAMES))
    if bad:
        p.error(f"--arms: unknown {', '.join(bad)}; arms: {', '.join(ARM_NAMES)}")
    plan_tree = "ppo+tree" in arms
    arms = [a for a in arms if a != "ppo+tree"]
    if plan_tree and "ppo" not in arms:
        for t in args.tasks:
            if not (run_dir(args.out, t, "ppo") / "summary.json").is_file():
                p.error(f"--arms ppo+tree: {run_dir(args.out, t, 'ppo')} holds no complete ppo "
                        "run; add ppo to --arms")
    try:  # every config and run directory is checked before anything trains
        jobs = [(t, a, arm_config(t, a, args.seeds, args.preset, args.set, args.budget))
                for t in args.tasks for a in arms]
        actions = [learning.plan(cfg, run_dir(args.out, t, a), args.force, args.restart_cut)
                   for t, a, cfg in jobs]
    except (ValueError, config.ConfigError) as e:
        p.error(str(e))
    for (t, a, cfg), action in zip(jobs, actions, strict=True):
        steps = cfg.num_iterations * cfg.batch_size
        print(f"[study] {t} {a}: {cfg.train.num_seeds} seeds x {steps} env steps, "
              f"{steps * runs.task_steps_per_env_step(cfg):.4g} task steps per seed ({action})",
              file=sys.stderr)
    if args.plan:
        return 0
    args.out.mkdir(parents=True, exist_ok=True)
    for (t, a, cfg), action in zip(jobs, actions, strict=True):
        d = run_dir(args.out, t, a)
        if action == "reuse":
            continue
        train.train(cfg, d, force=action == "train", resume=action == "resume", progress=True,
                    hooks=variance.hooks(cfg))
    if plan_tree:
        for t in args.tasks:
            s = tree_at_eval_scores(args.out, t, args.episodes)
            print(f"[study] {t} ppo+tree: mean return per seed {np.round(s, 1).tolist()}",
                  file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
