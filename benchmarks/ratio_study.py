"""The ratio study's plan: how PPO's ratio is clipped (``ppo.ratio_clip``) and which critic scores the
leaves in the update (``tree.update_leaf``), by estimator, at depth 2 (docs/algorithm.md, "The loss").

    python benchmarks/ratio_study.py --plan --out DIR        # print the stmax train commands
    python benchmarks/ratio_study.py --plan --out DIR --seeds 3 --branching 8,2

Each arm is one ``stmax train TASK --preset cpu --seeds 5`` run of the task's config at depth 2 with
``tree.estimator``, ``ppo.ratio_clip`` and ``tree.update_leaf`` set, into ``DIR/<task>-<arm>/``. The
arms are estimator exact x ratio_clip {parts, joint} x update_leaf {current, acting}, and estimator
snis x update_leaf {current, acting}: snis has one log-probability part, so its ``joint`` arm would
train bit for bit like ``parts`` and is left out (``--all`` prints it too). The commands are
independent: run them in any order, on any machine; `benchmarks/learning.py --report --out DIR`
tabulates the run directories they write. Nothing is trained by this script.
"""

from __future__ import annotations

import argparse
import itertools
import shlex

TASKS = ("cartpole-swingup", "pendulum-swingup")
ESTIMATORS = ("exact", "snis")
RATIO_CLIPS = ("parts", "joint")
UPDATE_LEAVES = ("current", "acting")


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
             all_arms: bool = False) -> list[list[str]]:
    """The study's ``stmax train`` argument lists, task by task, arm by arm."""
    cmds = []
    for task in tasks:
        for arm in arms(all_arms):
            cmds.append(["stmax", "train", task, "--preset", "cpu", "--seeds", str(seeds),
                         "--no-progress", "--out", f"{out.rstrip('/')}/{task}-{arm_name(arm)}",
                         "--set", "tree.depth=2", f"tree.branching=[{branching}]",
                         f"tree.estimator={arm['estimator']}", f"ppo.ratio_clip={arm['ratio_clip']}",
                         f"tree.update_leaf={arm['update_leaf']}"])
    return cmds


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--plan", action="store_true", help="print the study's commands (the default)")
    p.add_argument("--out", default="benchmarks/results/ratio", help="folder of the run directories")
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--branching", default="8,2", help="K,b_2 of the depth-2 tree (default 8,2)")
    p.add_argument("--tasks", nargs="+", default=list(TASKS))
    p.add_argument("--all", action="store_true", help="also snis's joint arms (same as parts)")
    args = p.parse_args(argv)
    cmds = commands(args.out, args.seeds, args.branching, tuple(args.tasks), args.all)
    print(f"# ratio study: {len(cmds)} runs ({len(args.tasks)} tasks x {len(cmds) // len(args.tasks)} "
          f"arms), {args.seeds} seeds each, CPU preset, depth 2, branching [{args.branching}]")
    for c in cmds:
        print(shlex.join(c))


if __name__ == "__main__":
    main()
