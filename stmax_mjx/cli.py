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


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="stmax", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("tasks", help="list the tasks: sizes, control timestep, episode length")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.set_defaults(func=_cmd_tasks)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
