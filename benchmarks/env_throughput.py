"""Agent steps per second of the batched task step against plain batched ``mjx.step``.

For each task and batch size it times ``--steps`` agent steps of ``jit(vmap(task.step))`` scanned
inside one jit (random actions in the action box), and the same actions each held for
``n_substeps`` plain ``mjx.step``s of ``task.model`` on the same initial batch: both do the same
physics, so ``ratio = time(task step) / time(n_substeps * mjx.step)`` is the overhead of the task
layer (observation, reward, termination, finiteness checks, the dm-control step ordering); the
target is <= 1.2. Compilation is timed separately, a warm-up run is excluded, every timing waits
on ``block_until_ready``, the timed runs of both alternate and the best of each is reported.
Results go to a table on stdout and to JSON (rewritten after each row, so a killed run keeps what
it measured).

    python benchmarks/env_throughput.py                               # all tasks, default sizes
    python benchmarks/env_throughput.py --tasks cartpole-swingup --batch-sizes 64,256 --steps 20
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import traceback

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

import jax  # noqa: E402
from _common import (  # noqa: E402
    CPU_BATCH_SIZES,
    FORCE_HELP,
    GPU_BATCH_SIZES,
    claim_out,
    finish,
    header,
    initial_states,
    measure,
    mjx_rollout,
    on_accelerator,
    parse_ints,
    parse_names,
    task_rollout,
    write_json,
)

import tasks  # noqa: E402

COLUMNS = (
    ("task", "task", ""),
    ("batch_size", "batch", "d"),
    ("n_substeps", "substeps", "d"),
    ("task_sps", "task steps/s", ",.0f"),
    ("mjx_sps", "mjx steps/s (x substeps)", ",.0f"),
    ("ratio", "ratio task/mjx", ".3f"),
    ("task_compile_s", "compile task (s)", ".1f"),
    ("mjx_compile_s", "compile mjx (s)", ".1f"),
)


def bench_row(name: str, batch: int, steps: int, repeats: int) -> dict:
    task = tasks.load(name)
    states = initial_states(task, batch)
    key = jax.random.key(1)
    r = measure(
        {"task": (task_rollout(task, steps), (states, key)),
         "mjx": (mjx_rollout(task, steps), (states.data, key))},
        repeats,
    )
    t, m = r["task"], r["mjx"]
    agent_steps = batch * steps
    return {
        "task": name,
        "batch_size": batch,
        "steps": steps,
        "n_substeps": task.n_substeps,
        "task_sps": agent_steps / t["best_s"],
        "mjx_sps": agent_steps / m["best_s"],
        "ratio": t["best_s"] / m["best_s"],
        "ratio_median": t["median_s"] / m["median_s"],
        "task_best_s": t["best_s"],
        "mjx_best_s": m["best_s"],
        "task_median_s": t["median_s"],
        "mjx_median_s": m["median_s"],
        "task_compile_s": t["compile_s"],
        "mjx_compile_s": m["compile_s"],
    }


def main(argv: list[str] | None = None) -> int:
    from stmax_mjx import runtime

    runtime.setup()  # before anything is lowered (see stmax_mjx/runtime.py)
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--tasks", default="all", help="comma-separated task names (default: all)")
    p.add_argument("--batch-sizes", default=None,
                   help=f"comma-separated (default: {','.join(map(str, GPU_BATCH_SIZES))} on an "
                        f"accelerator, {','.join(map(str, CPU_BATCH_SIZES))} on CPU)")
    p.add_argument("--steps", type=int, default=100, help="agent steps per timed run")
    p.add_argument("--repeats", type=int, default=5,
                   help="timed runs of each, interleaved (the best is reported)")
    p.add_argument("--out", type=pathlib.Path, default=None,
                   help="JSON file (default: benchmarks/results/env_throughput-<device>.json)")
    p.add_argument("--force", action="store_true", help=FORCE_HELP)
    args = p.parse_args(argv)

    names = parse_names(args.tasks, tasks.names())
    if args.batch_sizes:
        sizes = parse_ints(args.batch_sizes)
    else:
        sizes = list(GPU_BATCH_SIZES if on_accelerator() else CPU_BATCH_SIZES)
    out = claim_out(args, "env_throughput")
    payload = {**header(argv), "steps": args.steps, "repeats": args.repeats, "rows": []}
    print(f"device: {payload['device']}  steps: {args.steps}  repeats: {args.repeats}", flush=True)

    for name in names:
        for batch in sizes:
            try:
                row = bench_row(name, batch, args.steps, args.repeats)
            except Exception as e:  # a task that fails is recorded and the run goes on
                traceback.print_exc()
                row = {"task": name, "batch_size": batch, "error": f"{type(e).__name__}: {e}"}
            payload["rows"].append(row)
            write_json(out, payload)
            if "error" in row:
                print(f"{name} batch {batch}: ERROR {row['error']}", flush=True)
            else:
                print(f"{name:<20} batch {batch:>6}: task {row['task_sps']:>12,.0f} steps/s, "
                      f"mjx {row['mjx_sps']:>12,.0f}, ratio {row['ratio']:.3f} "
                      f"(compile {row['task_compile_s']:.1f}s / {row['mjx_compile_s']:.1f}s)",
                      flush=True)

    return finish(payload, COLUMNS, out, lambda r: f"{r['task']} batch {r['batch_size']}")


if __name__ == "__main__":
    sys.exit(main())
