"""Scaling of training over the devices of one host (`stmax train --devices N`), envs per device fixed.

For each device count N (``--devices``, default 1,2,4,8) and tree depth (``--depths``, default 0
and 2) it times the training iteration that ``stmax train --devices N`` runs (rollout, tree
expansion, GAE and the PPO epochs: `stmax_mjx.sharding`), with ``E = N x --envs-per-device`` envs
and one seed (so the env axis is the one split): compiled apart, one warm-up call, then
``--repeats`` calls each fed the state of the one before, the best reported. Rates:

* decisions/s: ``E x T / seconds`` (agent steps, T = ppo.num_steps);
* env steps/s: task steps, decisions/s x the tree's edges per decision (depth 0: 1);
* efficiency: ``rate(N) / (N x rate(1))`` at the same depth (1 is perfect scaling).

Every device count runs in its own child process, on CPU with
``XLA_FLAGS=--xla_force_host_platform_device_count=N`` (simulated devices; it must be set before
JAX creates its CPU client). Simulated devices share the host's cores, so on CPU the efficiency is
expected near 1/N (the same cores do N times the work): it checks that the sharded iteration runs,
not how it scales. The numbers that matter come from GPUs. A table goes to stdout, JSON to
``--out`` after every device count.

    python benchmarks/scaling.py                                  # GPUs: 1024 envs per device
    python benchmarks/scaling.py --envs-per-device 4 --set ppo.num_steps=8 ppo.num_epochs=1 \\
        network.policy_hidden=[16] network.value_hidden=[16]      # a tiny CPU check
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import subprocess
import sys
import time
import traceback
from typing import Any

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

_CHILD_ENV = dict(os.environ)  # before this process sets anything
if "--child" not in sys.argv:  # the parent only looks at the devices: leave their memory to children
    os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")

import jax  # noqa: E402
from _common import (  # noqa: E402
    FORCE_HELP,
    claim_out,
    finish,
    header,
    on_accelerator,
    parse_ints,
    write_json,
)

COLUMNS = (
    ("task", "task", ""),
    ("depth", "d", "d"),
    ("branching", "branching", ""),
    ("devices", "devices", "d"),
    ("envs", "E", "d"),
    ("decisions_per_s", "decisions/s", ",.0f"),
    ("env_steps_per_s", "env steps/s", ",.0f"),
    ("efficiency", "efficiency", ".3f"),
    ("iteration_s", "iteration (s)", ".4f"),
    ("compile_s", "compile (s)", ".1f"),
)
CPU_NOTE = ("simulated CPU devices (--xla_force_host_platform_device_count) sharing this host's "
            "cores: efficiency near 1/N is expected; GPUs give the scaling")
GPU_ENVS_PER_DEVICE, CPU_ENVS_PER_DEVICE = 1024, 8


def _config(args: argparse.Namespace, depth: int, devices: int):
    from stmax_mjx import config

    preset = args.preset if args.preset != "auto" else ("gpu" if on_accelerator() else "cpu")
    overrides = [*args.set, f"env.num_envs={devices * args.envs_per_device}", "train.num_seeds=1",
                 f"train.devices={devices}", "train.iterations_per_call=1", "eval.every=0",
                 f"tree.depth={depth}"]
    if depth:
        overrides.append(f"tree.branching=[{args.branching}]")
    return config.load(args.task, overrides=overrides, preset=preset)


def bench_row(args: argparse.Namespace, depth: int, devices: int) -> dict[str, Any]:
    """Time the training iteration of ``depth`` on ``devices`` devices (this process)."""
    from stmax_mjx import train

    cfg = _config(args, depth, devices)
    trainer = train.Trainer(cfg)
    ts = trainer.init(train.seed_keys(cfg))
    t0 = time.perf_counter()
    step = trainer.iteration.lower(ts).compile()
    compile_s = time.perf_counter() - t0
    ts, metrics = step(ts)
    jax.block_until_ready((ts, metrics))
    best = float("inf")
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        ts, metrics = step(ts)
        jax.block_until_ready((ts, metrics))
        best = min(best, time.perf_counter() - t0)
    decisions = cfg.batch_size / best
    per_decision = trainer.ppo.policy.training_task_steps_per_decision
    return {"task": cfg.task, "depth": depth,
            "branching": ",".join(map(str, cfg.tree.shape_branching())) if depth else "",
            "distill_coef": cfg.tree.distill_coef if depth else 0.0,
            "devices": devices, "sharded_axis": trainer.sharded_axis, "envs": cfg.env.num_envs,
            "envs_per_device": args.envs_per_device, "steps": cfg.ppo.num_steps,
            "task_steps_per_decision": per_decision, "iteration_s": best,
            "decisions_per_s": decisions, "env_steps_per_s": decisions * per_decision,
            "compile_s": compile_s}


def child(args: argparse.Namespace) -> int:
    """One device count: every depth's row, as JSON on the last line of stdout."""
    from stmax_mjx import runtime

    runtime.setup()  # before anything is lowered (see stmax_mjx/runtime.py)
    rows = []
    for depth in parse_ints(args.depths):
        try:
            rows.append(bench_row(args, depth, args.child))
        except Exception as e:  # recorded, and the other depths go on
            traceback.print_exc()
            rows.append({"task": args.task, "depth": depth, "devices": args.child,
                         "error": f"{type(e).__name__}: {e}"})
    print(json.dumps(rows))
    return 0


def _run_child(argv: list[str], devices: int, cpu: bool) -> list[dict[str, Any]]:
    env = dict(_CHILD_ENV)
    if cpu:
        flag = f"--xla_force_host_platform_device_count={devices}"
        env["XLA_FLAGS"] = f"{env.get('XLA_FLAGS', '')} {flag}".strip()
    p = subprocess.run([sys.executable, __file__, *argv, "--child", str(devices)], env=env,
                       capture_output=True, text=True)
    lines = p.stdout.strip().splitlines()
    if p.returncode == 0 and lines:
        try:
            return json.loads(lines[-1])
        except json.JSONDecodeError:
            pass
    tail = " | ".join(p.stderr.strip().splitlines()[-3:])
    return [{"devices": devices, "error": f"child exited {p.returncode}: {tail}"}]


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--task", default="cartpole-balance")
    p.add_argument("--devices", default="1,2,4,8", help="comma-separated device counts")
    p.add_argument("--depths", default="0,2", help="comma-separated tree depths")
    p.add_argument("--branching", default="8,2", help="tree widths at depth > 0 (default 8,2)")
    p.add_argument("--envs-per-device", type=int, default=None,
                   help=f"envs per device (default {GPU_ENVS_PER_DEVICE} on an accelerator, "
                        f"{CPU_ENVS_PER_DEVICE} on CPU)")
    p.add_argument("--preset", choices=["auto", "cpu", "gpu", "none"], default="auto",
                   help="size preset of the config (auto: gpu on an accelerator, else cpu)")
    p.add_argument("--set", nargs="+", default=[], metavar="KEY=VALUE", help="config overrides")
    p.add_argument("--repeats", type=int, default=5, help="timed iterations (the best is reported)")
    p.add_argument("--out", type=pathlib.Path, default=None,
                   help="JSON file (default: benchmarks/results/scaling-<device>.json)")
    p.add_argument("--force", action="store_true", help=FORCE_HELP)
    p.add_argument("--child", type=int, default=None, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.envs_per_device is None:
        args.envs_per_device = GPU_ENVS_PER_DEVICE if on_accelerator() else CPU_ENVS_PER_DEVICE
    if args.child is not None:
        return child(args)

    cpu = not on_accelerator()
    counts = parse_ints(args.devices)
    if not cpu and max(counts) > jax.device_count():
        print(f"note: {jax.device_count()} devices visible; counts above it fail", flush=True)
    out = claim_out(args, "scaling")
    payload = {**header(argv), "task": args.task, "envs_per_device": args.envs_per_device,
               "repeats": args.repeats, "overrides": args.set,
               "xla_flags": _CHILD_ENV.get("XLA_FLAGS", ""), "rows": []}
    if cpu:
        payload["note"] = CPU_NOTE
        print(f"note: {CPU_NOTE}", flush=True)
    print(f"device: {payload['device']}  task: {args.task}  envs per device: "
          f"{args.envs_per_device}  devices: {counts}", flush=True)
    base: dict[int, float] = {}
    for n in counts:
        for row in _run_child([*argv, "--envs-per-device", str(args.envs_per_device)], n, cpu):
            if "error" not in row:
                if n == 1:
                    base[row["depth"]] = row["decisions_per_s"]
                if row["depth"] in base:
                    row["efficiency"] = row["decisions_per_s"] / (n * base[row["depth"]])
                print(f"depth {row['depth']} on {n} device(s), {row['envs']} envs: "
                      f"{row['decisions_per_s']:,.0f} decisions/s, {row['env_steps_per_s']:,.0f} "
                      f"env steps/s, efficiency {row.get('efficiency', float('nan')):.3f}", flush=True)
            else:
                print(f"{n} device(s): ERROR {row['error']}", flush=True)
            payload["rows"].append(row)
        write_json(out, payload)
    return finish(payload, COLUMNS, out,
                  lambda r: f"depth {r.get('depth', '?')} on {r['devices']} device(s)")


if __name__ == "__main__":
    sys.exit(main())
