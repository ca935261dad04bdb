"""stmax: SoftTreeMax policy gradient on MuJoCo MJX (train, evaluate, record, export, plot)."""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import time


def _cmd_tasks(args: argparse.Namespace) -> int:
    import tasks

    rows = [tasks.describe(name) for name in tasks.names()]  # a static table: no model is built
    if args.json:
        print(json.dumps(rows, indent=2))
        return 0
    width = max([20] + [len(r["name"]) for r in rows])
    header = f"{'task':<{width}} {'obs':>4} {'act':>4} {'control dt':>10} {'substeps':>8} {'episode':>8}"
    print(header)
    print("-" * len(header))
    for r in rows:
        print(f"{r['name']:<{width}} {r['obs_size']:>4} {r['action_size']:>4} "
              f"{r['control_timestep']:>10.4g} {r['n_substeps']:>8} {r['episode_length']:>8}")
    return 0


def _several(args: argparse.Namespace) -> bool:
    """Whether ``stmax train`` was asked to join a multi-process run."""
    return bool(getattr(args, "distributed", None)) or any(
        getattr(args, k, None) is not None for k in ("coordinator", "num_processes", "process_id"))


def _cmd_train(args: argparse.Namespace) -> int:
    import dataclasses
    import pathlib
    import time

    import yaml

    from stmax_mjx import config, distributed, runs, sharding, train, variance

    if _several(args):  # before anything creates JAX's backend
        import tasks

        if args.task and args.task not in tasks.names():  # said at once, not after the join
            raise config.ConfigError(f"task: unknown task {args.task!r}; known tasks: "
                                     f"{', '.join(tasks.names())}")
        distributed.initialize(args.coordinator, args.num_processes, args.process_id,
                               auto=args.distributed == "auto", timeout=args.distributed_timeout)
    main = distributed.is_main()
    if args.resume:
        if args.task or args.config or args.set or args.seeds or args.out:
            raise UsageError("--resume DIR continues a run with its own config: give no TASK, "
                             "--config, --set, --seeds or --out")
        out = pathlib.Path(args.resume)
        if distributed.process_count() > 1:  # process 0 reads it (train.train reads it so too)
            cfg = config.from_run_dict(yaml.safe_load(distributed.from_main(
                lambda: config.dump(runs.load_run_config(out)))))
        else:
            cfg = runs.load_run_config(out)
        if args.devices is not None:
            cfg = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, devices=args.devices))
    else:
        if not args.task:
            raise UsageError("give a TASK (see `stmax tasks`) or --resume DIR")
        overrides = list(args.set or [])
        if args.seeds is not None:
            overrides.append(f"train.num_seeds={args.seeds}")
        if args.devices is not None:
            overrides.append(f"train.devices={args.devices}")
        preset = runs.default_preset() if args.preset == "auto" else args.preset
        notes: list[str] = []
        cfg = config.load(args.task, args.config, overrides, preset, notes=notes)
        for note in notes:  # tree.branching padded to tree.depth
            print(note, file=sys.stderr)
        stamp = time.strftime("%Y%m%d-%H%M%S")
        out = pathlib.Path(args.out) if args.out else pathlib.Path("runs") / f"{cfg.task}-{stamp}"
    n = sharding.resolve(cfg)
    rounded = config.rounding_note(cfg)
    if rounded and not args.resume and main:
        print(rounded, file=sys.stderr)
    procs = distributed.process_count()
    where = runs.default_preset() + (f" x {n} devices" if n > 1 else "") + (
        f" of {procs} processes" if procs > 1 else "")
    if main:
        print(f"stmax train {cfg.task}: {cfg.train.num_seeds} seed(s) x {cfg.env.num_envs} envs, "
              f"{cfg.num_iterations} iterations of {cfg.batch_size} env steps, tree depth "
              f"{cfg.tree.depth}, on {where} -> {out}", file=sys.stderr)
    summary = train.train(cfg, out, force=args.force, progress=not args.no_progress,
                          resume=bool(args.resume),
                          devices=cfg.train.devices if args.resume else None,
                          hooks=variance.hooks(cfg))  # train.variance_every
    final = summary.get("final_eval", {}).get("mean")
    line = f"done: {summary['env_steps_per_seed']} env steps per seed in {summary['wall_time_s']:.0f} s"
    if final:
        line += f"; eval return (deterministic) {final['return_mean']:.1f} +- {final['return_std']:.1f}"
    if main:
        print(line + f"; results in {out}", file=sys.stderr)
    return 0


def _cmd_eval(args: argparse.Namespace) -> int:
    from stmax_mjx import evaluate

    evaluate.check_episodes(args.episodes)
    policy = evaluate.load_policy(args.run_dir, args.checkpoint, args.seed_index,
                                  tree_free=args.policy == "proposal", tree=args.set,
                                  warn=_warn)
    # every check that can refuse before the compile line
    evaluate.check_eval_memory(policy, args.episodes if args.backend == "mjx" else 1)
    with _compiling("the evaluation rollout"):
        result = evaluate.evaluate(policy, args.episodes, args.mode, args.seed, args.backend)
    print(json.dumps(result, indent=2) if args.json else evaluate.format_result(result))
    return 0


def _cmd_export(args: argparse.Namespace) -> int:
    from stmax_mjx import evaluate, exported

    out = exported.check_out(args.out, args.force)  # before loading anything
    policy = evaluate.load_policy(args.run_dir, args.checkpoint, args.seed_index, tree_free=True,
                                  warn=_warn)
    path = evaluate.export_policy(policy, out, args.force)
    alone = f", the proposal alone of a depth-{policy.depth} tree run" if policy.depth else ""
    print(f"exported {policy.task.name} (checkpoint {policy.iteration}, {policy.env_steps} env steps, "
          f"seed {policy.seed_index}{alone}) -> {path}")
    return 0


def _cmd_record(args: argparse.Namespace) -> int:
    import pathlib

    from stmax_mjx import evaluate, record

    record.check_settings(args.episodes, args.width, args.height, args.fps, args.max_steps)
    record.check_out(pathlib.Path(args.out), args.force)
    policy = evaluate.load_policy(args.run_dir, args.checkpoint, args.seed_index,
                                  tree_free=args.policy == "proposal", tree=args.set,
                                  warn=_warn)
    t0 = time.perf_counter()

    def compiling() -> None:  # once the recording's checks have passed, before the rollout compiles
        nonlocal t0
        print("compiling the evaluation rollout...", file=sys.stderr, flush=True)
        t0 = time.perf_counter()

    summary = record.record(policy, args.out, episodes=args.episodes, mode=args.mode,
                            camera=args.camera, width=args.width, height=args.height,
                            fps=args.fps, max_steps=args.max_steps, seed=args.seed,
                            force=args.force, progress=not args.no_progress, before_rollout=compiling)
    print(f"compiled and ran the evaluation rollout in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    if summary.get("note"):
        print(f"note: {summary['note']}", file=sys.stderr)
    returns = " ".join(f"{r:.2f}" for r in summary["returns"])
    print(f"recorded {summary['episodes']} episode(s) of {summary['task']} (checkpoint "
          f"{summary['iteration']}, mode {summary['mode']}), returns {returns} -> {args.out}")
    return 0


def _cmd_plot(args: argparse.Namespace) -> int:
    import pathlib

    from stmax_mjx import plot

    if args.recording:
        if args.run_dirs:
            raise UsageError("give either RUN_DIRs or --recording DIR, not both")
        out = plot.plot_recording(args.recording, args.out)
    else:
        if not args.run_dirs:
            raise UsageError("give one or more RUN_DIRs, or --recording DIR")
        default = (pathlib.Path(args.run_dirs[0]) / "learning_curve.png" if len(args.run_dirs) == 1
                   else pathlib.Path("learning_curves.png"))
        out = plot.plot_runs(args.run_dirs, args.out or default, args.x, args.mode)
    print(f"wrote {out}")
    return 0


def _cmd_variance(args: argparse.Namespace) -> int:
    import pathlib
    import shlex

    from stmax_mjx import train, variance

    if (args.run_dir is None) == (args.task is None):
        raise UsageError("give a RUN_DIR or --task TASK (one of them)")
    if args.warmup < 0 or args.batches_per_call < 1 or args.bootstrap < 100:
        raise UsageError("--warmup must be >= 0, --batches-per-call >= 1, --bootstrap >= 100")
    if args.json and not pathlib.Path(args.json).resolve().parent.is_dir():
        raise UsageError(f"--json {args.json}: folder {pathlib.Path(args.json).parent} does not exist")
    preset = train.default_preset() if args.preset == "auto" else args.preset
    plan = variance.plan(run_dir=args.run_dir, task=args.task, checkpoint=args.checkpoint,
                         at_return=args.at_return, depths=args.depths, overrides=args.set or [],
                         preset=preset, batches=args.batches)
    doc = variance.run_plan(plan, args.batches, warmup=args.warmup, normaliser=args.normaliser,
                            batches_per_call=args.batches_per_call, bootstrap=args.bootstrap,
                            progress=not args.no_progress,
                            command="stmax " + shlex.join(sys.argv[1:]))
    print(variance.format_table(doc))
    if args.json:
        pathlib.Path(args.json).write_text(json.dumps(doc))
        print(f"wrote {args.json}", file=sys.stderr)
    return 0


def _warn(message: str) -> None:
    """One line on stderr (stdout stays the command's output, e.g. --json)."""
    print(f"warning: {message}", file=sys.stderr)


@contextlib.contextmanager
def _compiling(what: str):
    """``compiling WHAT...`` on stderr before the block and its seconds after (the block compiles
    and then runs what it compiled: the seconds are both)."""
    print(f"compiling {what}...", file=sys.stderr, flush=True)
    t0 = time.perf_counter()
    yield
    print(f"compiled and ran {what} in {time.perf_counter() - t0:.0f} s", file=sys.stderr)


def _add_policy_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("run_dir", metavar="RUN_DIR", help="a run directory written by `stmax train`")
    p.add_argument("--checkpoint", type=int, metavar="ITER",
                   help="iteration of the checkpoint (default: the newest)")
    p.add_argument("--seed-index", type=int, default=0, metavar="I",
                   help="which of the run's seeds (default 0)")
    p.add_argument("--mode", choices=["sample", "mean", "argmax"], default="mean",
                   help="sample: the stochastic policy; mean: deterministic (the squashed Gaussian "
                        "mean; a tree: the probability-weighted mean of its candidates); argmax: "
                        "SoftTreeMax's most likely candidate (= mean for a Gaussian)")
    p.add_argument("--seed", type=int, default=0, help="seed of the episodes' randomness")
    p.add_argument("--policy", choices=["run", "proposal"], default="run",
                   help="run: the run's own policy (the tree at depth > 0); proposal: the proposal "
                        "alone, its mean or samples by --mode: no tree and no simulator call beyond "
                        "the environment's own step (a tree-free controller)")
    p.add_argument("--set", nargs="+", action="extend", metavar="tree.KEY=VALUE",
                   help="plan with another tree than the run's, on a run of any depth (PPO runs "
                        "too): e.g. --set tree.depth=2 tree.branching=[32,4] tree.edge_steps=4 "
                        "tree.beta_init=1. The run's actor is the proposal, its critic the value "
                        "leaf; beta is tree.beta_init if set here (or the run has none), else the "
                        "run's. Only tree.* keys")



class UsageError(Exception):
    """Bad command-line usage (reported as a one-line error)."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="stmax", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("tasks", help="list the tasks: sizes, control timestep, episode length")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.set_defaults(func=_cmd_tasks)

    p = sub.add_parser("train", help="train a task with PPO / SoftTreeMax")
    p.add_argument("task", nargs="?", help="task name, e.g. cartpole-swingup")
    p.add_argument("--config", help="YAML file overlaid on configs/defaults.yaml and configs/TASK.yaml")
    p.add_argument("--set", nargs="+", action="extend", metavar="KEY=VALUE",
                   help="override config keys, e.g. --set ppo.gamma=0.99 env.num_envs=256")
    p.add_argument("--seeds", type=int, help="independent seeds trained at once (vmapped)")
    p.add_argument("--devices", type=int, metavar="N",
                   help="devices of this host to train on, the envs split over them (default: every "
                        "visible device, also N=0; sets train.devices; with --resume: continue on N devices)")
    p.add_argument("--out", help="run directory (default runs/TASK-DATE-TIME)")
    p.add_argument("--force", action="store_true", help="overwrite an existing run directory")
    p.add_argument("--resume", metavar="DIR", help="continue the run in DIR from its last checkpoint")
    p.add_argument("--preset", choices=["auto", "cpu", "gpu", "none"], default="auto",
                   help="size preset from the config files (auto: gpu if JAX sees one, else cpu)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    g = p.add_argument_group("several processes (hosts), with jax.distributed: docs/distributed.md")
    g.add_argument("--coordinator", metavar="HOST:PORT",
                   help="address of process 0, where it serves JAX's coordination service (every "
                        "process gives the same)")
    g.add_argument("--num-processes", type=int, metavar="N", help="processes of the run")
    g.add_argument("--process-id", type=int, metavar="I", help="this process, 0..N-1 (0 writes the "
                   "run directory)")
    g.add_argument("--distributed", choices=["auto"],
                   help="auto: the coordinator, N and I from the cluster's environment (SLURM's "
                        "srun, Open MPI, Kubernetes; JAX's cluster detection)")
    g.add_argument("--distributed-timeout", type=float, default=120, metavar="S",
                   help="seconds to wait for every process to join (then exit 2) and after which a "
                        "process that stopped sending heartbeats ends the others (one line each, "
                        "exit 2; default 120)")
    p.set_defaults(func=_cmd_train)

    p = sub.add_parser("eval", help="evaluate a trained policy: returns of full episodes")
    _add_policy_args(p)
    p.add_argument("--episodes", type=int, default=16, metavar="N", help="episodes (default 16)")
    p.add_argument("--backend", choices=["mjx", "dm_control"], default="mjx",
                   help="mjx: all episodes at once on MJX; dm_control: dm-control's own environment "
                        "(C MuJoCo), one step at a time. A tree run's tree still runs on MJX: at "
                        "every step dm-control's physics is mirrored into an MJX state, the tree "
                        "expands from it, and the chosen action steps dm-control; --policy proposal "
                        "runs in dm-control alone, with no MJX state")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.set_defaults(func=_cmd_eval)

    p = sub.add_parser("record", help="record episodes of a trained policy: MP4s, trajectory.npz")
    _add_policy_args(p)
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (must be new or empty)")
    p.add_argument("--episodes", type=int, default=1, metavar="N", help="episodes (default 1)")
    p.add_argument("--camera", metavar="ID", help="camera id or name (default 0; -1: free camera)")
    p.add_argument("--width", type=int, default=320, metavar="W", help="frame width (even)")
    p.add_argument("--height", type=int, default=240, metavar="H", help="frame height (even)")
    p.add_argument("--fps", type=float, help="video frame rate (default 1/control timestep, at most 60)")
    p.add_argument("--max-steps", type=int, metavar="S",
                   help="stop each episode after S steps (default: the full episode)")
    p.add_argument("--force", action="store_true", help="replace a non-empty --out")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_record)

    p = sub.add_parser("export", help="write a run's tree-free policy to one file "
                                      "(stmax_mjx.exported.load reads it)")
    p.add_argument("run_dir", metavar="RUN_DIR", help="a run directory written by `stmax train`")
    p.add_argument("--out", required=True, metavar="FILE",
                   help="the policy file (.npz; refused if it exists, unless --force)")
    p.add_argument("--checkpoint", type=int, metavar="ITER",
                   help="iteration of the checkpoint (default: the newest)")
    p.add_argument("--seed-index", type=int, default=0, metavar="I",
                   help="which of the run's seeds (default 0)")
    p.add_argument("--force", action="store_true", help="overwrite an existing FILE")
    p.set_defaults(func=_cmd_export)

    p = sub.add_parser("plot", help="learning curves of runs, or the rewards of a recording")
    p.add_argument("run_dirs", nargs="*", metavar="RUN_DIR", help="run directories to compare")
    p.add_argument("--recording", metavar="DIR", help="plot a recording of `stmax record` instead")
    p.add_argument("--out", metavar="FILE.png", help="image file (default RUN_DIR/learning_curve.png "
                   "for one run, ./learning_curves.png for several, DIR/rewards.png for a recording)")
    p.add_argument("--x", choices=["steps", "task_steps", "time"], default="steps",
                   help="x axis: env steps, task steps (env steps plus the tree's: the compute) or "
                        "wall-clock time")
    p.add_argument("--mode", choices=["mean", "sample", "proposal"], default="mean",
                   help="which of the training-time evaluations to plot")
    p.set_defaults(func=_cmd_plot)
    p = sub.add_parser(
        "variance", help="policy-gradient variance at fixed parameters, by tree depth",
        description="Draw N independent rollout batches per depth at fixed parameters (a checkpoint "
        "of RUN_DIR, each seed its own, or --task's initial parameters) and report, per parameter "
        "group (proposal, leaf, log_beta, all), the variance of the batch policy gradient (ratio 1, "
        "raw GAE advantages, no value loss or entropy), the squared norm of its mean, their ratio "
        "(normalised variance) and the mean cosine between batches, with bootstrap 95% intervals. "
        "A checkpoint of one depth is measured at another with the same proposal (phi is the "
        "proposal at every depth), the run's critic as the value leaf, and beta from the run or "
        "fixed with --set tree.learn_beta=false tree.beta_init=B; tree.branching is cut to each "
        "depth. See docs/variance.md.")
    p.add_argument("run_dir", nargs="?", metavar="RUN_DIR", help="a run directory of `stmax train`")
    p.add_argument("--task", help="measure this task's config at its initial parameters instead")
    p.add_argument("--checkpoint", type=int, metavar="ITER", help="checkpoint iteration (default: newest)")
    p.add_argument("--at-return", type=float, metavar="F",
                   help="per seed, the first checkpoint whose evaluation return reached F x that "
                        "seed's final return (needs checkpoints at evaluated iterations)")
    p.add_argument("--depths", type=int, nargs="+", metavar="D", help="depths to measure (default: the "
                   "config's)")
    p.add_argument("--batches", type=int, default=32, metavar="N", help="batches per depth (>= 8, "
                   "default 32)")
    p.add_argument("--set", nargs="+", action="extend", metavar="KEY=VALUE",
                   help="override config keys of the measurement, e.g. tree.variant=E")
    p.add_argument("--preset", choices=["auto", "cpu", "gpu", "none"], default="auto",
                   help="size preset with --task (auto: gpu if JAX sees one, else cpu)")
    p.add_argument("--warmup", type=int, default=0, metavar="W", help="roll each env a random "
                   "0..W steps with the proposal before a batch (default 0: batches from resets)")
    p.add_argument("--normaliser", choices=["auto", "visited", "source"], default="auto",
                   help="observation statistics: visited = of the states the proposal visits in "
                        "W + T steps from reset; source = the parameters' own (a checkpoint's "
                        "running statistics; at initial parameters, reset states only); auto "
                        "(default): visited at initial parameters, source at a checkpoint")
    p.add_argument("--batches-per-call", type=int, default=1, metavar="K",
                   help="batches vmapped into one call (more fills a GPU; default 1)")
    p.add_argument("--bootstrap", type=int, default=1000, metavar="B", help="bootstrap replicates")
    p.add_argument("--json", metavar="FILE", help="write every figure (and the Gram matrices) here")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_variance)
    return parser


def main(argv: list[str] | None = None) -> int:
    from stmax_mjx import runtime

    parser = build_parser()
    args = parser.parse_args(argv)
    if args.func is _cmd_tasks:  # a static table: imports neither JAX nor MuJoCo, builds no model
        return args.func(args)
    # before anything imports mujoco (MUJOCO_GL) or lowers a task step (see stmax_mjx/runtime.py)
    runtime.setup()
    from stmax_mjx.checkpoint import CheckpointError
    from stmax_mjx.config import ConfigError
    from stmax_mjx.exported import ExportError
    from stmax_mjx.runs import RunError
    from tasks import UnknownTaskError

    try:
        return args.func(args)
    except (UsageError, ConfigError, RunError, CheckpointError, UnknownTaskError, ExportError) as e:
        print(f"stmax {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"stmax {args.command}: interrupted", file=sys.stderr)
        return 130


def entry(argv: list[str] | None = None) -> int:
    """The ``stmax`` program: `main`, except that a process of a multi-process ``stmax train``
    runs as the child of a supervising parent (`stmax_mjx.supervise`: one line where JAX ends the
    process because the coordinator died). The child re-runs this process's command line."""
    from stmax_mjx import supervise

    argv = sys.argv[1:] if argv is None else argv
    if not supervise.supervised():
        try:
            args = build_parser().parse_args(argv)
        except SystemExit as e:  # --help, or a usage error: argparse has printed it
            return int(e.code or 0)
        if args.func is _cmd_train and _several(args):
            return supervise.run()
    return main(argv)


if __name__ == "__main__":
    sys.exit(entry())
