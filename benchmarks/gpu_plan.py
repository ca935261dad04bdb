"""Run a plan of learning benchmarks side by side on one device, within a deadline, resumably.

    python benchmarks/gpu_plan.py estimators --runs benchmarks/results/gpu/plan-estimators \\
        --pack $OUT/plan.tar.gz --deadline 540 --parallel 6
    python benchmarks/gpu_plan.py distill --runs /tmp/d --steps 2048 --seeds 1   # a quick check

A plan is a named list of jobs (`PLANS`), each one `benchmarks/learning.py` command with its own
output folder ``RUNS/<job>``. Up to ``--parallel`` jobs run at once (they share the device: small
runs leave it mostly idle one at a time); at ``--deadline`` seconds (or on SIGINT/SIGTERM) the jobs
still running get SIGINT, and those not ended ``--grace`` seconds later are killed. Every job folder
then gets ``learning.py --report`` (its table and ``learning.json``, cut runs included), and
``--pack`` writes ``RUNS`` into one ``.tar.gz`` (a device returns few files), without the
checkpoints unless ``--pack-checkpoints``. Running the plan again on the same folder (on a device:
the next call on the same machine, whose working tree keeps ``RUNS``) goes on where it stopped:
`learning.py` reuses complete runs and resumes cut ones from their last checkpoint, and the jobs
load their compiled functions from JAX's persistent compilation cache in ``RUNS/.jax_cache``
instead of compiling them again (``--no-compile-cache``: compile afresh; the pack leaves the cache
out). ``--steps``
and ``--seeds`` replace every job's (a quick check of a plan; its runs are not the plan's).
``RUNS/plan.json`` keeps, over the calls on one folder, each job's status and its learning.py
arguments as run.

The ``compute`` plans are `compute_study.py`'s equal-compute study (CPU preset; ``compute-gpu``: the
GPU preset), one job per task and arm, all writing into ``RUNS/study`` (resumable the same way);
tabulate it with ``compute_study.py --report --out RUNS/study``. Jobs that share a device share its
wall-clock: compare such runs at equal env steps and task steps, not in seconds.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import pathlib
import signal
import subprocess
import sys
import tarfile
import time
from typing import Any

HERE = pathlib.Path(__file__).resolve().parent
CART = ["cartpole-swingup", "--preset", "cpu", "--seeds", "5", "--steps", "150000"]
PEND = ["pendulum-swingup", "--preset", "cpu", "--seeds", "5", "--steps", "600000"]

CHEETAH = ["cheetah-run", "--preset", "cpu", "--seeds", "5", "--steps", "120000"]
# Distillation (tree.distill_coef): its coefficients, and per task the CPU benchmark's best depth
# (docs/benchmarks.md, "CPU, learning by depth"; cheetah-run's depth 3 costs 2x its depth 2), a
# budget of whole iterations (CPU preset: 2048 env steps each) and an evaluation period.
DISTILL_COEFS = (0.1, 1.0)
DISTILL_TASKS = (([*CART[:-1], "163840"], 3, 10), ([*PEND[:-1], "614400"], 2, 30), (CHEETAH, 2, 20))


def _distill_jobs() -> list[tuple[str, list[str]]]:
    """Per task: depth 0, depth 1 (K = 8) and the best depth (widths 8, 2, 2) without distillation,
    then depths 1 and best with each coefficient; every run evaluates mean, sample and (trees)
    proposal at the same env steps."""
    jobs = []
    for c in (None, *DISTILL_COEFS):
        for base, best, every in DISTILL_TASKS:
            name = base[0].split("-")[0]
            depths = "0,1," + str(best) if c is None else f"1,{best}"
            extra = [f"tree.distill_coef={0 if c is None else c:g}"]
            jobs.append((f"{name}-{'base' if c is None else f'distill{c:g}'}",
                         [*base, "--depths", depths, "--branching", "8,2,2",
                          "--set", f"eval.every={every}", *extra]))
    return jobs


def distill_off(largs: list[str]) -> list[str]:
    """learning.py arguments ``largs`` with ``tree.distill_coef=0`` first in their ``--set`` (a new
    ``--set`` before ``--out``, else at the end), unless they set the coefficient already."""
    largs = list(largs)
    if any(a.startswith("tree.distill_coef=") for a in largs):
        return largs
    if "--set" in largs:
        i, add = largs.index("--set") + 1, ["tree.distill_coef=0"]
    else:
        i, add = largs.index("--out") if "--out" in largs else len(largs), ["--set", "tree.distill_coef=0"]
    largs[i:i] = add
    return largs


def undistilled(jobs: list[tuple[str, list[str]]]) -> list[tuple[str, list[str]]]:
    """``jobs`` without distillation: plans whose committed results were trained without it, the
    default then, keep it off so that they reproduce them."""
    return [(job, distill_off(largs)) for job, largs in jobs]


STUDY_TASKS = ("cartpole-swingup", "pendulum-swingup", "cheetah-run", "walker-walk")
# `compute_study.py` arms, one job each (ppo with its tree-at-evaluation arm), in priority order:
# every task's ppo and tree-m first, then the arms that compare them.
STUDY_ARMS = (("ppo", "ppo,ppo+tree"), ("tree-m", "tree-m"), ("ppo-wide", "ppo-wide"),
              ("tree-m1", "tree-m1"), ("tree-random", "tree-random"), ("ppo-wide1", "ppo-wide1"))


def _study_jobs(preset: str) -> list[tuple[str, list[str]]]:
    """The equal-compute study (`compute_study.py`, 10 seeds) as one job per task and arm; every
    job writes its arm into ``RUNS/study/``."""
    return [(f"{task}-{name}", [STUDY, task, "--arms", arms, "--preset", preset, "--restart-cut"])
            for name, arms in STUDY_ARMS for task in STUDY_TASKS]


STUDY = "compute_study.py"  # a job whose arguments start with this runs that script, not learning.py


def _ratio_jobs() -> list[tuple[str, list[str]]]:
    """`ratio_study.py`'s arms (ppo.ratio_clip x tree.update_leaf by estimator, depth 2, [8, 2], 5
    seeds, the CPU preset's 1M env steps per seed) as learning.py jobs, one per task and arm."""
    import ratio_study

    return [(f"{task}-{ratio_study.arm_name(arm)}",
             [task, "--preset", "cpu", "--seeds", "5", "--steps", "1000000", "--depths", "2",
              "--branching", "8,2", "--tag", f"{arm['ratio_clip']}-{arm['update_leaf']}",
              "--set", f"tree.estimator={arm['estimator']}", f"ppo.ratio_clip={arm['ratio_clip']}",
              f"tree.update_leaf={arm['update_leaf']}", "eval.every=20", "train.checkpoint_every=20"])
            for task in ratio_study.TASKS for arm in ratio_study.arms()]


# name -> [(job, learning.py arguments)], in priority order.
PLANS: dict[str, list[tuple[str, list[str]]]] = {
    "estimators": undistilled([
        ("cartpole-snis", [*CART, "--depths", "0,1,2", "--branching", "8,2", "--set", "eval.every=20"]),
        ("cartpole-exact", [*CART, "--depths", "1,2", "--branching", "8,2",
                            "--set", "eval.every=20", "tree.estimator=exact"]),
        ("pendulum-snis", [*PEND, "--depths", "0,1,2", "--branching", "8,2", "--set", "eval.every=40"]),
        ("pendulum-exact", [*PEND, "--depths", "1,2", "--branching", "8,2",
                            "--set", "eval.every=40", "tree.estimator=exact"]),
        ("cartpole-paper", [*CART, "--depths", "2", "--branching", "8,2", "--tag", "paper",
                            "--set", "eval.every=20", "tree.leaf=learned", "tree.behaviour=uniform"]),
        ("cartpole-beta0", [*CART, "--depths", "1", "--branching", "8", "--tag", "beta0",
                            "--set", "eval.every=20", "tree.learn_beta=false", "tree.beta_init=0.001"]),
    ]),
    "estimators-gpu": undistilled([  # the GPU configs (2048 envs), depth 1 (K = 8), both estimators
        *[(f"{task}-{est}", [task, "--preset", "gpu", "--seeds", "5", "--steps", str(n), "--depths", "1",
                             "--branching", "8", "--set", "eval.every=10", "train.checkpoint_every=10",
                             f"tree.estimator={est}"])
          for task, n in (("cartpole-swingup", 3_000_000), ("pendulum-swingup", 4_000_000),
                          ("cheetah-run", 2_000_000)) for est in ("snis", "exact")],
    ]),
    "depth-gpu": undistilled([  # the GPU configs (2048 envs), 5 seeds: walker-walk and cheetah-run by depth
        *[(f"{task}-d{d}", [task, "--preset", "gpu", "--seeds", "5", "--steps", str(n), "--depths", str(d),
                            "--branching", "8,2", "--set", f"eval.every={every}", "eval.num_envs=32",
                            "train.checkpoint_every=1000"])
          for task, runs in (("walker-walk", ((0, 6_000_000, 10), (1, 1_500_000, 4), (2, 600_000, 2))),
                             ("cheetah-run", ((0, 12_000_000, 20), (1, 3_000_000, 5), (2, 1_200_000, 2))))
          for d, n, every in runs],
    ]),
    "distill": _distill_jobs(),  # docs/benchmarks.md, "Distillation and the tree-free policy"
    "compute": _study_jobs("cpu"),  # docs/learning.md, "Equal compute" (the CPU preset's configs)
    "compute-gpu": _study_jobs("gpu"),  # the same study at the GPU configs (2048 envs per seed)
    "ratio": _ratio_jobs(),  # ratio_study.py's arms (docs/algorithm.md, "The loss")
    "smoke": [  # a few seconds on a CPU: checks the plan machinery
        ("tiny", ["pendulum-swingup", "--preset", "cpu", "--seeds", "1", "--steps", "2048",
                  "--depths", "0", "--set", "eval.every=0", "network.policy_hidden=[8]",
                  "network.value_hidden=[8]"]),
    ],
}


def command(largs: list[str], runs: pathlib.Path, name: str) -> list[str]:
    """The job's command line: `compute_study.py` into ``RUNS/study`` or `learning.py` into
    ``RUNS/<job>``."""
    if largs and largs[0] == STUDY:
        return [sys.executable, str(HERE / STUDY), *largs[1:], "--out", str(runs / "study")]
    return [sys.executable, str(HERE / "learning.py"), *largs, "--out", str(runs / name)]


def override(largs: list[str], steps: int | None, seeds: int | None) -> list[str]:
    """``largs`` with ``--steps`` and ``--seeds`` replaced (or added) where given (a study job:
    ``--budget`` for ``--steps``)."""
    out = list(largs)
    study = bool(out) and out[0] == STUDY
    for flag, value in (("--budget" if study else "--steps", steps), ("--seeds", seeds)):
        if value is None:
            continue
        if flag in out:
            out[out.index(flag) + 1] = str(value)
        else:
            out += [flag, str(value)]
    return out


def _interrupt(signum, frame) -> None:
    raise KeyboardInterrupt


def stop(running: dict[str, tuple[subprocess.Popen, Any]], grace: float) -> None:
    """SIGINT to every running job at once (a run saves its checkpoint where it can), then, after
    ``grace`` seconds for all of them together, SIGKILL to the job's process group for those still
    running: a job inside a compile cannot take the signal until the compile ends."""
    for proc, _ in running.values():
        proc.send_signal(signal.SIGINT)
    end = time.monotonic() + grace
    for proc, _ in running.values():
        try:
            proc.wait(max(0.0, end - time.monotonic()))
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


CACHE = ".jax_cache"  # RUNS/.jax_cache: the jobs' persistent compilation cache


def job_env(runs: pathlib.Path, cache: bool) -> dict[str, str]:
    """The jobs' environment: device memory shared (no preallocation) and, with ``cache``, JAX's
    persistent compilation cache in ``RUNS/.jax_cache``, so that a job resumed by a later call on
    the same machine loads its compiled functions instead of compiling them again (a walker-walk
    tree arm compiles for minutes)."""
    env = {**os.environ, "XLA_PYTHON_CLIENT_PREALLOCATE": "false"}
    if cache:
        env["JAX_COMPILATION_CACHE_DIR"] = str((runs / CACHE).resolve())
        env["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "1"
    return env


def pack(runs: pathlib.Path, path: pathlib.Path, checkpoints: bool = False) -> None:
    """``runs`` into the ``.tar.gz`` at ``path`` (a device returns few, small files): without the
    runs' ``checkpoints/`` folders unless ``checkpoints`` (they can be hundreds of MB per run and
    stay in ``runs`` for the next call on the same machine)."""
    def keep(info: tarfile.TarInfo) -> tarfile.TarInfo | None:
        parts = pathlib.PurePosixPath(info.name).parts
        if CACHE in parts:  # compiled functions: for this machine only
            return None
        return info if checkpoints or "checkpoints" not in parts else None

    with tarfile.open(path, "w:gz") as tar:
        tar.add(runs, arcname=runs.name, filter=keep)


def write_record(runs: pathlib.Path, plan: str, status: dict[str, str], jobs: dict[str, list[str]],
                 seconds: float) -> None:
    """``RUNS/plan.json``: each job's status and learning.py arguments, merged with what earlier
    calls of the same plan on this folder wrote (their jobs stay; a job run again is updated)."""
    path = runs / "plan.json"
    try:
        held = json.loads(path.read_text()) if path.is_file() else {}
    except json.JSONDecodeError:
        held = {}
    held = held if isinstance(held, dict) and held.get("plan") == plan else {}
    path.write_text(json.dumps({"plan": plan, "status": {**held.get("status", {}), **status},
                                "jobs": {**held.get("jobs", {}), **jobs},
                                "seconds": held.get("seconds", 0.0) + seconds}, indent=2))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("plan", choices=sorted(PLANS))
    p.add_argument("--runs", required=True, help="folder of the job folders (kept, resumable)")
    p.add_argument("--pack", help="write the runs folder to this .tar.gz at the end")
    p.add_argument("--pack-checkpoints", action="store_true",
                   help="pack the runs' checkpoints too (by default they stay in RUNS)")
    p.add_argument("--deadline", type=float, default=540.0, help="seconds before running jobs stop")
    p.add_argument("--grace", type=float, default=20.0,
                   help="seconds the jobs get, all together, to stop on SIGINT before they are killed")
    p.add_argument("--parallel", type=int, default=4, help="jobs at once")
    p.add_argument("--only", default="", help="comma-separated job names (default: all)")
    p.add_argument("--steps", type=int, help="override every job's env steps per seed (a quick check)")
    p.add_argument("--seeds", type=int, help="override every job's seeds (a quick check)")
    p.add_argument("--no-compile-cache", action="store_true",
                   help="compile every job afresh (default: JAX's persistent compilation cache in "
                        "RUNS/.jax_cache, left out of --pack)")
    args = p.parse_args(argv)
    jobs = [(name, override(largs, args.steps, args.seeds)) for name, largs in PLANS[args.plan]]
    if args.only:
        wanted = args.only.split(",")
        unknown = sorted(set(wanted) - {j for j, _ in jobs})
        if unknown:
            names = ", ".join(j for j, _ in jobs)
            p.error(f"--only: no job {unknown[0]!r} in plan {args.plan}; jobs: {names}")
        jobs = [j for j in jobs if j[0] in wanted]
    if args.parallel < 1:
        p.error(f"--parallel {args.parallel}: must be >= 1")
    runs = pathlib.Path(args.runs)
    runs.mkdir(parents=True, exist_ok=True)
    env = job_env(runs, not args.no_compile_cache)
    t0 = time.monotonic()
    pending, running, status = list(jobs), {}, {}
    signal.signal(signal.SIGTERM, _interrupt)
    try:
        while pending or running:
            while pending and len(running) < args.parallel:
                name, largs = pending.pop(0)
                log = open(runs / f"{name}.log", "a")  # noqa: SIM115 (closed when the job ends)
                cmd = command(largs, runs, name)
                log.write(f"$ {' '.join(cmd)}\n")
                log.flush()
                running[name] = (subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env,
                                                  start_new_session=True), log)  # its own process group
                print(f"[plan] started {name}", flush=True)
            time.sleep(2)
            for name, (proc, log) in list(running.items()):
                if proc.poll() is not None:
                    status[name] = "complete" if proc.returncode == 0 else f"exit {proc.returncode}"
                    log.close()
                    del running[name]
                    print(f"[plan] {name}: {status[name]} at {time.monotonic() - t0:.0f} s", flush=True)
            if time.monotonic() - t0 > args.deadline:
                stop(running, args.grace)
                for name, (_, log) in running.items():
                    log.close()
                    status[name] = "cut at the deadline"
                    print(f"[plan] {name}: {status[name]}", flush=True)
                running.clear()
                for name, _ in pending:
                    status[name] = "not started"
                pending.clear()
    except KeyboardInterrupt:
        stop(running, args.grace)
        for name, (_, log) in running.items():
            log.close()
            status[name] = "interrupted"
        for name, _ in pending:
            status[name] = "not started"
        print("[plan] interrupted: the running jobs stopped", flush=True)
    for name, _ in jobs:
        folder = runs / name  # (a study job's arm is in RUNS/study: compute_study.py --report)
        if folder.is_dir() and any((d / "config.yaml").is_file() for d in folder.iterdir()):
            with open(runs / f"{name}.log", "a") as log:
                subprocess.run([sys.executable, str(HERE / "learning.py"), "--report", "--out", str(folder)],
                               stdout=log, stderr=subprocess.STDOUT, env=env)
    write_record(runs, args.plan, status, dict(jobs), time.monotonic() - t0)
    if args.pack:
        pack(runs, pathlib.Path(args.pack), args.pack_checkpoints)
    for name, _ in jobs:
        print(f"{name}: {status.get(name, '?')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
