"""The ``stmax`` command line."""

from __future__ import annotations

import argparse
import json
import sys


def _cmd_tasks(args: argparse.Namespace) -> int:
    import tasks

    rows = [tasks.load(name).describe() for name in tasks.names()]
    if args.json:
        print(json.dumps(rows, indent=2))
        return 0
    header = f"{'task':<20} {'obs':>4} {'act':>4} {'control dt':>10} {'substeps':>8} {'episode':>8}"
    print(header)
    print("-" * len(header))
    for r in rows:
        print(f"{r['name']:<20} {r['obs_size']:>4} {r['action_size']:>4} "
              f"{r['control_timestep']:>10.4g} {r['n_substeps']:>8} {r['episode_length']:>8}")
    return 0


def _cmd_train(args: argparse.Namespace) -> int:
    import pathlib
    import time

    from stmax_mjx import config, train

    if args.resume:
        if args.task or args.config or args.set or args.seeds or args.out:
            raise UsageError("--resume DIR continues a run with its own config: give no TASK, "
                             "--config, --set, --seeds or --out")
        out = pathlib.Path(args.resume)
        cfg = train.load_run_config(out)
    else:
        if not args.task:
            raise UsageError("give a TASK (see `stmax tasks`) or --resume DIR")
        overrides = list(args.set or [])
        if args.seeds is not None:
            overrides.append(f"train.num_seeds={args.seeds}")
        preset = train.default_preset() if args.preset == "auto" else args.preset
        cfg = config.load(args.task, args.config, overrides, preset)
        stamp = time.strftime("%Y%m%d-%H%M%S")
        out = pathlib.Path(args.out) if args.out else pathlib.Path("runs") / f"{cfg.task}-{stamp}"
    print(f"stmax train {cfg.task}: {cfg.train.num_seeds} seed(s) x {cfg.env.num_envs} envs, "
          f"{cfg.num_iterations} iterations of {cfg.batch_size} env steps, tree depth "
          f"{cfg.tree.depth}, on {train.default_preset()} -> {out}", file=sys.stderr)
    summary = train.train(cfg, out, force=args.force, progress=not args.no_progress,
                          resume=bool(args.resume))
    final = summary.get("final_eval", {}).get("mean")
    line = f"done: {summary['env_steps_per_seed']} env steps per seed in {summary['wall_time_s']:.0f} s"
    if final:
        line += f"; eval return (deterministic) {final['return_mean']:.1f} +- {final['return_std']:.1f}"
    print(line + f"; results in {out}", file=sys.stderr)
    return 0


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
    p.add_argument("--out", help="run directory (default runs/TASK-DATE-TIME)")
    p.add_argument("--force", action="store_true", help="overwrite an existing run directory")
    p.add_argument("--resume", metavar="DIR", help="continue the run in DIR from its last checkpoint")
    p.add_argument("--preset", choices=["auto", "cpu", "gpu", "none"], default="auto",
                   help="size preset from the config files (auto: gpu if JAX sees one, else cpu)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_train)
    return parser


def main(argv: list[str] | None = None) -> int:
    from stmax_mjx.checkpoint import CheckpointError
    from stmax_mjx.config import ConfigError
    from stmax_mjx.train import RunError
    from tasks import UnknownTaskError

    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except (UsageError, ConfigError, RunError, CheckpointError, UnknownTaskError) as e:
        print(f"stmax {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"stmax {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
