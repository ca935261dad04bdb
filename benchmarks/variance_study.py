"""The gradient-variance study (docs/variance.md): `stmax variance` over depths and tree options, at
initial parameters and at checkpoints matched by return, on cartpole-swingup and pendulum-swingup.

    python benchmarks/variance_study.py --out DIR                    # the full study (CPU preset)
    python benchmarks/variance_study.py --out DIR --parallel 8 --deadline 7200
    python benchmarks/variance_study.py --out DIR --runs cartpole-swingup=RUN_DIR
    python benchmarks/variance_study.py --out DIR --tiny             # minutes: validates the pipeline
    python benchmarks/variance_study.py --out DIR --dry-run          # the plan and its cost, no work

Per task: a training run (``stmax train TASK --preset cpu --seeds 5``, depth 0, a checkpoint and an
evaluation every 20 iterations, all checkpoints kept; or the run given with ``--runs``; none when
``--stages init`` alone is asked for), then jobs of
``stmax variance`` at three *stages*: ``init`` (the run's initial parameters: the task config's
``PPO.init`` of the same seeds), ``r30`` and ``r70`` (per seed, the first checkpoint whose evaluation
return reached 30% / 70% of that seed's final return, ``--at-return``). The design is factorial-lite:

* ``sweep``: the default configuration (C-variant, value leaf, proposal behaviour, snis, beta fixed
  at 1: ``tree.learn_beta=false``, widths ``tree.branching=[8,2,2,2]`` cut to each depth) at depths
  0, 1, 2, 3, and ``sweep-w32``: depth 4 with ``tree.max_width=32``;
* one factor at a time, each at depths 1 and 2: ``estimator-exact``, ``beta-learned``
  (``tree.learn_beta=true``, beta from the run: its initial 1); and at depths 2 and 3, where they
  change the tree (at depth 1 each candidate has one leaf, so that E = C, and no action is drawn
  below the root): ``variant-E``, ``behaviour-uniform``, ``behaviour-gaussian``.

Each job is one ``stmax variance`` process writing ``DIR/<task>/<stage>/<job>.json`` (every figure and
the Gram matrices, from which `benchmarks/variance_report.py` computes the ratios to depth 0 of the
same stage); a job whose JSON exists is skipped (the study resumes). ``--parallel N`` runs N jobs
side by side (training runs too; ``--platform cpu``: on the CPU cores even where JAX sees a GPU);
``--deadline SECONDS`` starts no job after that many seconds and
stops running ones at it (their JSON is then missing, and the next call redoes them). The plan and an
estimated cost are printed first.

``--design leaf`` is the study of the leaf score's gradient, the one SoftTreeMax's variance bound is
about (`LEAF_GROUPS`; ``--groups`` picks some). A group is a tree configuration with a learned leaf
(variant, behaviour, edge steps; beta fixed at 1 unless the group learns it) and its depths; per
group and depth one training run of that configuration (``DIR/runs/<task>-<group>-d<depth>``, CPU
preset, ``--seeds`` seeds, `LEAF_STEPS` env steps, an evaluation and a kept checkpoint every 10
iterations). Measurements, each one ``stmax variance`` JSON in ``DIR/<task>/<stage>/``:

* ``<group>-d<depth>`` (stages r30, r70): each run at its own checkpoints and depth;
* ``<group>-shared`` (stages init, r30, r70): one set of parameters at every depth of the group, the
  task config's initial parameters (init) or the group's lowest-depth run's checkpoints, so that
  the leaf's ratios to the lowest depth are paired (same seeds and batches);
* ``<group>-shared-beta<B>`` (stages init, r70): the same with beta fixed at each of `LEAF_BETAS`.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import pathlib
import subprocess
import sys
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
TASKS = ("cartpole-swingup", "pendulum-swingup")
BASE = ["tree.variant=C", "tree.leaf=value", "tree.behaviour=proposal", "tree.estimator=snis",
        "tree.learn_beta=false", "tree.beta_init=1.0", "tree.branching=[8,2,2,2]"]
# (job name, depths, overrides on top of BASE)
JOBS = [
    ("sweep", (0, 1, 2, 3), []),
    ("sweep-w32", (4,), ["tree.max_width=32"]),
    ("variant-E", (2, 3), ["tree.variant=E"]),
    ("estimator-exact", (1, 2), ["tree.estimator=exact"]),
    ("beta-learned", (1, 2), ["tree.learn_beta=true"]),
    ("behaviour-uniform", (2, 3), ["tree.behaviour=uniform"]),
    ("behaviour-gaussian", (2, 3), ["tree.behaviour=gaussian"]),
]
STAGES = {"init": None, "r30": 0.3, "r70": 0.7}
# The leaf design: (task, group, overrides of training and measurement, depths). At depth 1 the
# variant and the behaviour change nothing (each candidate is one leaf, no action drawn below the
# root): only C with the proposal measures depth 1, and the other groups' shared measurements
# start at depth 2. Held edges (tree.edge_steps) make depth x edge steps x control step span
# 0.04 to 0.96 s of look-ahead.
LEAF_BASE = ["tree.leaf=learned", "tree.estimator=snis", "tree.learn_beta=false", "tree.beta_init=1.0"]
LEAF_GROUPS = [
    ("cartpole-swingup", "C-proposal", ["tree.variant=C", "tree.behaviour=proposal"], (1, 2, 3, 4)),
    ("cartpole-swingup", "C-uniform", ["tree.variant=C", "tree.behaviour=uniform"], (2, 3, 4)),
    ("cartpole-swingup", "E-proposal", ["tree.variant=E", "tree.behaviour=proposal"], (2, 3, 4)),
    ("cartpole-swingup", "E-uniform", ["tree.variant=E", "tree.behaviour=uniform"], (2, 3, 4)),
    ("cartpole-swingup", "C-proposal-m4", ["tree.variant=C", "tree.behaviour=proposal",
                                           "tree.edge_steps=4"], (1, 2, 3, 4)),
    ("cartpole-swingup", "C-proposal-m16", ["tree.variant=C", "tree.behaviour=proposal",
                                            "tree.edge_steps=16"], (1, 2)),
    ("pendulum-swingup", "C-proposal-m16", ["tree.variant=C", "tree.behaviour=proposal",
                                            "tree.edge_steps=16"], (1, 2, 3)),
    ("cartpole-swingup", "C-proposal-learned-beta", ["tree.variant=C", "tree.behaviour=proposal",
                                                     "tree.learn_beta=true"], (1, 2, 3, 4)),
]
LEAF_WIDTHS = (8, 2, 2, 2)
LEAF_STEPS = 327_680
LEAF_BETAS = (0.001, 10.0)
LEAF_TRAIN_SET = ["train.checkpoint_every=10", "eval.every=10", "train.keep_checkpoints=100000",
                  "train.iterations_per_call=10"]
# Tiny leaf design: one group at depths 1 and 2, 2 seeds, a short run (TINY_TRAIN), stages init, r30.
TINY_LEAF_GROUPS = [("cartpole-swingup", "C-proposal", ["tree.variant=C", "tree.behaviour=proposal"],
                     (1, 2))]
TRAIN_SET = ["train.checkpoint_every=20", "eval.every=20", "train.keep_checkpoints=100000",
             "train.iterations_per_call=10"]
# Tiny: one task, 2 seeds, a short run, small batches, two stages, three jobs.
TINY_TRAIN = ["train.total_env_steps=20480", "env.num_envs=32", "train.checkpoint_every=2",
              "eval.every=2", "train.iterations_per_call=1", "eval.num_envs=4",
              "train.keep_checkpoints=100000", "ppo.num_steps=16"]
TINY_JOBS = [("sweep", (0, 1), []), ("estimator-exact", (1,), ["tree.estimator=exact"])]

# Rough cost model (seconds), from this 2-core Intel Xeon: a process start, a compile per depth, and
# task steps per second of a measurement (all seeds together) and of training.
PROCESS_S = 15.0
COMPILE_S = {0: 60.0, 1: 80.0, 2: 120.0, 3: 160.0, 4: 200.0}
MEASURE_STEPS_PER_S = 80_000.0
TRAIN_STEPS_PER_S = 15_000.0
TRAIN_COMPILE_S = 60.0


@dataclasses.dataclass
class Job:
    kind: str  # "train" or "measure"
    task: str
    out: pathlib.Path
    argv: list[str]
    cost_s: float
    needs: pathlib.Path | None = None  # a run directory that must be trained first
    label: str = ""


def edges(depth: int, max_width: int = 0) -> int:
    from stmax_mjx.tree import TreeShape

    if depth == 0:
        return 0
    return TreeShape((8, 2, 2, 2)[:depth], max_width=max_width).edges


def measure_cost(depths, overrides, seeds, batches, envs, steps, warmup) -> float:
    width = 32 if "tree.max_width=32" in overrides else 0
    m = next((int(o.split("=")[1]) for o in overrides if o.startswith("tree.edge_steps=")), 1)
    total = PROCESS_S
    for d in depths:
        task_steps = seeds * batches * envs * (steps * (edges(d, width) * m + 1) + warmup)
        total += COMPILE_S[d] + task_steps / MEASURE_STEPS_PER_S
    return total


def record_call(path: pathlib.Path, tiny: bool, jobs: list[Job], base: list[str] = BASE) -> None:
    """Append this call (its command, date and jobs) to ``study.json``'s ``calls``: a study
    resumed over several calls, or on several machines, keeps every call's command."""
    held: dict = {}
    if path.is_file():
        try:
            held = json.loads(path.read_text())
        except json.JSONDecodeError:
            held = {}
    calls = list(held.get("calls", []))
    if "command" in held:  # a file written before ``calls`` existed: its one call
        calls.append({k: held[k] for k in ("command", "date", "jobs") if k in held})
    calls.append({"command": " ".join(sys.argv), "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
                  "jobs": [j.label for j in jobs]})
    path.write_text(json.dumps({"tiny": bool(held.get("tiny", False)) or tiny, "base": base,
                                "calls": calls}, indent=1))


def _variance_argv(args: argparse.Namespace, source: list[str], depths, batches: int,
                   path: pathlib.Path) -> list[str]:
    """``stmax variance SOURCE...`` for one measurement (SOURCE: a run or ``--task``, then its
    ``--set`` overrides), writing its JSON to PATH."""
    return [sys.executable, "-m", "stmax_mjx.cli", "variance", *source, "--depths",
            *map(str, depths), "--batches", str(batches), "--warmup", str(args.warmup),
            "--no-progress", "--batches-per-call", str(args.batches_per_call), "--json", str(path)]


def plan(args: argparse.Namespace) -> list[Job]:
    out = pathlib.Path(args.out)
    py = [sys.executable, "-m", "stmax_mjx.cli"]
    given = dict(item.split("=", 1) for item in args.runs or [])
    tasks = [TASKS[0]] if args.tiny else list(args.tasks)
    jobs_def = TINY_JOBS if args.tiny else JOBS
    stages = {"init": None, "r30": 0.3} if args.tiny else STAGES
    train_set = TINY_TRAIN if args.tiny else TRAIN_SET
    seeds, batches = (2, 8) if args.tiny else (args.seeds, args.batches)
    envs, steps = (32, 16) if args.tiny else (64, 32)
    train_steps = 20480 if args.tiny else 1_000_000
    size = [s for s in train_set if s.split("=")[0] in ("env.num_envs", "ppo.num_steps")]
    needs_run = any(frac is not None and (not args.stages or stage in args.stages)
                    for stage, frac in stages.items())  # the init stage needs no training run
    jobs: list[Job] = []
    for task in tasks:
        run = pathlib.Path(given[task]) if task in given else out / "runs" / task
        if task not in given and needs_run:
            argv = [*py, "train", task, "--preset", "cpu", "--seeds", str(seeds), "--no-progress",
                    "--set", *train_set, *(args.train_set or [])]
            if (run / "checkpoints").is_dir() and not (run / "summary.json").is_file():
                argv = [*py, "train", "--resume", str(run), "--no-progress"]
            else:
                argv += ["--out", str(run)]
            cost = TRAIN_COMPILE_S + seeds * train_steps / TRAIN_STEPS_PER_S
            jobs.append(Job("train", task, run / "summary.json", argv, cost, label=f"train {task}"))
        for stage, frac in stages.items():
            if args.stages and stage not in args.stages:
                continue
            for name, depths, overrides in jobs_def:
                if args.jobs and name not in args.jobs:
                    continue
                path = out / task / stage / f"{name}.json"
                src = (["--task", task, "--preset", "cpu", "--set", f"train.num_seeds={seeds}", *size]
                       if frac is None else [str(run), "--at-return", str(frac), "--set"])
                argv = _variance_argv(args, [*src, *BASE, *overrides], depths, batches, path)
                cost = measure_cost(depths, overrides, seeds, batches, envs, steps, args.warmup)
                jobs.append(Job("measure", task, path, argv, cost,
                                needs=None if frac is None else run, label=f"{task} {stage} {name}"))
    return jobs


def _branching(depth: int) -> str:
    return f"tree.branching=[{','.join(map(str, LEAF_WIDTHS[:depth]))}]"


def leaf_groups(args: argparse.Namespace) -> list[tuple[str, str, list[str], tuple[int, ...]]]:
    if args.tiny:
        return TINY_LEAF_GROUPS
    return [g for g in LEAF_GROUPS
            if (not args.groups or g[1] in args.groups) and (g[0] in args.tasks)]


def plan_leaf(args: argparse.Namespace) -> list[Job]:
    """The jobs of ``--design leaf`` (the module docstring): per group, a training run per depth,
    then its measurements."""
    out = pathlib.Path(args.out)
    py = [sys.executable, "-m", "stmax_mjx.cli"]
    stages = {"init": None, "r30": 0.3} if args.tiny else STAGES
    seeds, batches = (2, 8) if args.tiny else (args.seeds, args.batches)
    train_set = (TINY_TRAIN if args.tiny
                 else [*LEAF_TRAIN_SET, f"train.total_env_steps={LEAF_STEPS}"])
    size = [s for s in train_set if s.split("=")[0] in ("env.num_envs", "ppo.num_steps")]
    envs, steps = (32, 16) if args.tiny else (64, 32)
    train_steps = 20480 if args.tiny else LEAF_STEPS
    needs_run = any(frac is not None and (not args.stages or stage in args.stages)
                    for stage, frac in stages.items())  # the init stage needs no training run
    jobs: list[Job] = []

    def measure(task, stage, name, src, over, depths, needs):
        path = out / task / stage / f"{name}.json"
        if args.stages and stage not in args.stages:
            return
        argv = _variance_argv(args, [*src, *over], depths, batches, path)
        jobs.append(Job("measure", task, path, argv,
                        measure_cost(depths, over, seeds, batches, envs, steps, args.warmup),
                        needs=needs, label=f"{task} {stage} {name}"))

    for task, group, over, depths in leaf_groups(args):
        # the full widths with their depth (valid on any run's config; each measured depth cuts
        # them, and a training run sets its own depth and widths after these)
        over = [*LEAF_BASE, *over, f"tree.depth={len(LEAF_WIDTHS)}", _branching(len(LEAF_WIDTHS))]
        m = next((int(o.split("=")[1]) for o in over if o.startswith("tree.edge_steps=")), 1)
        runs = {}
        for d in depths:
            run = out / "runs" / f"{task}-{group}-d{d}"
            runs[d] = run
            if not needs_run:
                continue
            if (run / "checkpoints").is_dir() and not (run / "summary.json").is_file():
                argv = [*py, "train", "--resume", str(run), "--no-progress"]
            else:
                argv = [*py, "train", task, "--preset", "cpu", "--seeds", str(seeds), "--no-progress",
                        "--set", *over, f"tree.depth={d}", _branching(d), *train_set,
                        *(args.train_set or []), "--out", str(run)]
            cost = TRAIN_COMPILE_S + seeds * train_steps * (edges(d) * m + 1) / TRAIN_STEPS_PER_S
            jobs.append(Job("train", task, run / "summary.json", argv, cost,
                            label=f"train {task} {group} d{d}"))
        init = ["--task", task, "--preset", "cpu", "--set", f"train.num_seeds={seeds}", *size]
        for stage, frac in stages.items():
            if frac is not None:
                for d in depths:
                    measure(task, stage, f"{group}-d{d}", [str(runs[d]), "--at-return", str(frac),
                                                           "--set"], over, (d,), runs[d])
            low = runs[depths[0]]
            src = init if frac is None else [str(low), "--at-return", str(frac), "--set"]
            need = None if frac is None else low
            measure(task, stage, f"{group}-shared", src, over, depths, need)
            if stage in ("init", "r70") and "tree.learn_beta=true" not in over and not args.tiny:
                for b in LEAF_BETAS:
                    measure(task, stage, f"{group}-shared-beta{b:g}", src,
                            [*over, f"tree.beta_init={b:g}"], depths, need)
    return jobs


def done(job: Job) -> bool:
    return job.out.is_file()


def ready(job: Job, jobs: list[Job]) -> bool:
    if job.needs is None:
        return True
    return all(done(j) for j in jobs if j.kind == "train" and j.out.parent == job.needs)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True, help="results folder (the study resumes in it)")
    p.add_argument("--design", choices=["value", "leaf"], default="value",
                   help="value: the value-leaf study of the proposal's gradient (JOBS); leaf: the "
                        "learned leaf's gradient (LEAF_GROUPS, training runs of their own)")
    p.add_argument("--groups", nargs="+", metavar="GROUP",
                   help="with --design leaf: only these groups "
                        f"({', '.join(sorted({g[1] for g in LEAF_GROUPS}))})")
    p.add_argument("--tasks", nargs="+", default=list(TASKS))
    p.add_argument("--runs", nargs="+", metavar="TASK=RUN_DIR", help="reuse these training runs")
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--batches", type=int, default=32)
    p.add_argument("--warmup", type=int, default=200, help="stmax variance --warmup (default 200)")
    p.add_argument("--batches-per-call", type=int, default=1)
    p.add_argument("--train-set", nargs="+", metavar="KEY=VALUE", help="extra overrides of the runs")
    p.add_argument("--parallel", type=int, default=1, metavar="N", help="jobs side by side")
    p.add_argument("--deadline", type=float, metavar="SECONDS", help="stop after this many seconds")
    p.add_argument("--platform", choices=["auto", "cpu"], default="auto",
                   help="cpu: the jobs run on CPU cores (JAX_PLATFORMS=cpu) even where JAX sees a GPU")
    p.add_argument("--jobs", nargs="+", metavar="JOB",
                   help=f"only these jobs ({', '.join(j[0] for j in JOBS)})")
    p.add_argument("--stages", nargs="+", choices=list(STAGES), help="only these stages")
    p.add_argument("--compile-cache", metavar="DIR",
                   help="JAX's persistent compilation cache for the jobs (a job's stages then compile once)")
    p.add_argument("--fast-compile", action="store_true",
                   help="XLA:CPU at -O0 with the loop emitters (the tests' flags): compiles about 2x faster, "
                        "runs about 1.3x slower, same float32 arithmetic")
    p.add_argument("--tiny", action="store_true", help="a few minutes' version, to validate")
    p.add_argument("--dry-run", action="store_true", help="print the plan and its cost only")
    args = p.parse_args(argv)
    if args.parallel < 1:
        p.error("--parallel must be >= 1")
    unknown = sorted(set(args.jobs or []) - {j[0] for j in JOBS})
    if unknown:
        p.error(f"--jobs: no job {unknown[0]!r}; jobs: {', '.join(j[0] for j in JOBS)}")
    for item in args.runs or []:
        task, _, run = item.partition("=")
        if task not in TASKS or not (pathlib.Path(run) / "config.yaml").is_file():
            p.error(f"--runs {item}: expected TASK=RUN_DIR with TASK in {TASKS} and a run directory")
    if args.groups and args.design != "leaf":
        p.error("--groups needs --design leaf")
    bad = sorted(set(args.groups or []) - {g[1] for g in LEAF_GROUPS})
    if bad:
        p.error(f"--groups: no group {bad[0]!r}; groups: {', '.join(sorted({g[1] for g in LEAF_GROUPS}))}")
    if args.design == "leaf" and (args.jobs or args.runs):
        p.error("--jobs and --runs belong to --design value")
    out = pathlib.Path(args.out)
    jobs = plan_leaf(args) if args.design == "leaf" else plan(args)
    todo = [j for j in jobs if not done(j)]
    total = sum(j.cost_s for j in todo)
    print(f"variance study -> {out}: {len(jobs)} jobs, {len(jobs) - len(todo)} done, {len(todo)} to do; "
          f"estimated {total / 60:.0f} min of work, about {total / 60 / args.parallel:.0f} min with "
          f"--parallel {args.parallel} (a rough model: 2-core Intel Xeon compile and step rates)")
    for j in jobs:
        state = "done" if done(j) else f"~{j.cost_s / 60:.1f} min"
        print(f"  {j.label:<44} {state}")
    if args.dry_run:
        return 0
    out.mkdir(parents=True, exist_ok=True)
    record_call(out / "study.json", args.tiny, jobs, LEAF_BASE if args.design == "leaf" else BASE)
    env = {**os.environ, "XLA_PYTHON_CLIENT_PREALLOCATE": "false",
           "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))}
    if args.platform == "cpu":
        env["JAX_PLATFORMS"] = "cpu"
    if args.compile_cache:
        env["JAX_COMPILATION_CACHE_DIR"] = str(pathlib.Path(args.compile_cache).resolve())
    if args.tiny or args.fast_compile:  # compile fast (the tests' flags)
        env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=0 "
                            "--xla_cpu_use_fusion_emitters=false").strip()
    t0 = time.time()
    running: dict[subprocess.Popen, Job] = {}
    failed: list[str] = []
    logs = out / "logs"
    logs.mkdir(exist_ok=True)
    while True:
        now = time.time() - t0
        for proc, job in list(running.items()):
            if proc.poll() is not None:
                del running[proc]
                ok = proc.returncode == 0 and done(job)
                print(f"[{now:6.0f} s] {'done' if ok else 'FAILED'}: {job.label}", flush=True)
                if not ok:
                    failed.append(job.label)
            elif args.deadline and now > args.deadline:
                proc.kill()
        if args.deadline and now > args.deadline:
            if running:
                continue
            print(f"deadline of {args.deadline:.0f} s reached; run again to continue")
            break
        pending = [j for j in jobs if not done(j) and j not in running.values() and j.label not in failed]
        if not pending and not running:
            break
        for job in pending:
            if len(running) >= args.parallel:
                break
            if not ready(job, jobs):
                continue
            job.out.parent.mkdir(parents=True, exist_ok=True)
            print(f"[{now:6.0f} s] start: {job.label}", flush=True)
            with open(logs / (job.label.replace(" ", "_") + ".log"), "w") as log:  # the child keeps it
                proc = subprocess.Popen(job.argv, cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT)
            running[proc] = job
        if not running and pending and not any(ready(j, jobs) for j in pending):
            print("jobs wait for a training run that failed: " + ", ".join(j.label for j in pending[:3]))
            break
        time.sleep(1.0)
    print(f"finished in {time.time() - t0:.0f} s; {len(failed)} failed"
          + (f" ({', '.join(failed)}; logs in {logs})" if failed else ""))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
