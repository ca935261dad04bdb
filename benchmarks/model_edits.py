"""Measured speed effect of each optional model edit of each task.

For every `ModelEdit` of a task that is not ``required`` (MJX runs the model without it), this times
``--steps`` batched agent steps (``jit(vmap(task.step))`` scanned in one jit, random actions) of the
task built without that edit, ``TaskClass(edits=all but it)``, against the task with all its edits,
on the same batch size. ``speedup = time(without edit) / time(with all edits)``: how much faster the
edit makes the task step (> 1: the edit helps). Timings alternate between the two variants and the
best of each is reported; compilation is timed separately and a warm-up run excluded. Tasks whose
edits are all required get a row saying so. Table on stdout, JSON rewritten after each row.

    python benchmarks/model_edits.py                                  # all tasks
    python benchmarks/model_edits.py --tasks cartpole-swingup --batch-size 64 --steps 20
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
    FORCE_HELP,
    claim_out,
    finish,
    header,
    initial_states,
    measure,
    on_accelerator,
    parse_names,
    task_rollout,
    write_json,
)

import tasks  # noqa: E402

GPU_BATCH_SIZE = 16384
CPU_BATCH_SIZE = 256

COLUMNS = (
    ("task", "task", ""),
    ("edit", "edit", ""),
    ("batch_size", "batch", "d"),
    ("with_sps", "steps/s with all edits", ",.0f"),
    ("without_sps", "steps/s without this edit", ",.0f"),
    ("speedup", "speedup from edit", ".2f"),
    ("note", "note", ""),
)


def bench_task(name: str, batch: int, steps: int, repeats: int) -> list[dict]:
    task = tasks.load(name)
    optional = [e for e in task.edits if not e.required]
    if not optional:
        required = ", ".join(e.name for e in task.edits)
        note = f"no optional edits (required: {required})" if required else "no model edits"
        return [{"task": name, "edit": None, "batch_size": batch, "note": note}]
    cls = tasks.task_class(name)
    key = jax.random.key(1)
    with_all = (task_rollout(task, steps), (initial_states(task, batch), key))
    rows = []
    for edit in optional:
        variant = cls(edits=tuple(e for e in task.edits if e is not edit))
        r = measure(
            {"with": with_all,
             "without": (task_rollout(variant, steps), (initial_states(variant, batch), key))},
            repeats,
        )
        w, wo = r["with"], r["without"]
        rows.append({
            "task": name,
            "edit": edit.name,
            "reason": edit.reason,
            "batch_size": batch,
            "steps": steps,
            "with_sps": batch * steps / w["best_s"],
            "without_sps": batch * steps / wo["best_s"],
            "speedup": wo["best_s"] / w["best_s"],
            "speedup_median": wo["median_s"] / w["median_s"],
            "with_best_s": w["best_s"],
            "without_best_s": wo["best_s"],
            "with_compile_s": w["compile_s"],
            "without_compile_s": wo["compile_s"],
        })
    return rows


def main(argv: list[str] | None = None) -> int:
    from stmax_mjx import runtime

    runtime.setup()  # before anything is lowered (see stmax_mjx/runtime.py)
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--tasks", default="all", help="comma-separated task names (default: all)")
    p.add_argument("--batch-size", type=int, default=None,
                   help=f"default: {GPU_BATCH_SIZE} on an accelerator, {CPU_BATCH_SIZE} on CPU")
    p.add_argument("--steps", type=int, default=100, help="agent steps per timed run")
    p.add_argument("--repeats", type=int, default=5,
                   help="timed runs of each variant, interleaved (the best is reported)")
    p.add_argument("--out", type=pathlib.Path, default=None,
                   help="JSON file (default: benchmarks/results/model_edits-<device>.json)")
    p.add_argument("--force", action="store_true", help=FORCE_HELP)
    args = p.parse_args(argv)

    names = parse_names(args.tasks, tasks.names())
    batch = args.batch_size or (GPU_BATCH_SIZE if on_accelerator() else CPU_BATCH_SIZE)
    out = claim_out(args, "model_edits")
    payload = {**header(argv), "steps": args.steps, "repeats": args.repeats, "rows": []}
    print(f"device: {payload['device']}  batch: {batch}  steps: {args.steps}", flush=True)

    for name in names:
        try:
            rows = bench_task(name, batch, args.steps, args.repeats)
        except Exception as e:  # a task that fails is recorded and the run goes on
            traceback.print_exc()
            rows = [{"task": name, "batch_size": batch, "error": f"{type(e).__name__}: {e}"}]
        payload["rows"].extend(rows)
        write_json(out, payload)
        for r in rows:
            if "error" in r:
                print(f"{name}: ERROR {r['error']}", flush=True)
            elif r.get("edit") is None:
                print(f"{name}: {r['note']}", flush=True)
            else:
                print(f"{name:<20} {r['edit']:<24} with {r['with_sps']:>12,.0f} steps/s, "
                      f"without {r['without_sps']:>12,.0f}, speedup {r['speedup']:.2f}",
                      flush=True)

    return finish(payload, COLUMNS, out, lambda r: r['task'])


if __name__ == "__main__":
    sys.exit(main())
