"""SoftTreeMax cost: tree edges per second of the expansion against bare batched ``mjx.step``,
agent decisions per second of training, and memory, by depth and width.

For each task and tree shape (``--branchings``, each also with ``--max-widths`` where pruning changes
it) it measures, side by side in one run:

* **expansion**: ``jit(TreePolicy.expand)`` over E root states (``--envs``) -- proposal network at
  every node, one batched ``task.step`` per level, pruning -- against **bare physics**: the same
  levels as plain ``vmap(mjx.step)`` of ``task.model``, ``n_substeps`` per edge, on the same batch
  (level ``l`` steps ``E x width_{l-1} x b_l`` states, copied from the previous level and, where the
  tree prunes, cut to ``E x max_width``), random controls, no observation, reward, network or
  pruning. Tree edges are ``E x TreeShape.edges``; ``ratio = time(bare) / time(tree)`` is the
  fraction of the physical limit the expansion reaches (target >= 0.8). Two more variants split
  the difference: **task step**, the same levels as plain batched ``task.step`` (physics plus
  observation, reward and termination; no network, no tree), and **vmapped step**, the expansion
  with the per-root step vmapped over envs instead of one call on the flattened batch
  (`TreePolicy.node_step` replaced by ``vmap(task.step)``). The timed runs of all four alternate
  and the best of each is reported; compilation is timed separately.
* **training**: ``jit(ppo.iteration)`` with that tree (collect ``T = ppo.num_steps`` decisions of E
  envs, then the PPO epochs): agent decisions per second ``E x T / time``, and, for reference, the
  same for depth 0 (plain PPO) once per task. ``--no-train`` skips it.
* **memory**: XLA's compiled-memory estimate of each function (arguments + outputs + temporaries,
  ``Compiled.memory_analysis``; available on every backend) and, where JAX exposes
  ``memory_stats`` (GPU), the device's peak bytes in use so far (a running maximum over the run,
  so rows come smallest first).

``--no-split`` times only the expansion and bare physics (half the compiles).
``--compile-cache DIR --precompile N`` compiles the rows in N child processes while the parent
times earlier rows (the parent then loads each row from the cache; the compile seconds reported
are the children's); ``--compile-only`` fills the cache and times nothing.

The run config is the task's (``configs/``, preset ``gpu`` on an accelerator, else ``cpu``) with
``env.num_envs = --envs`` and the tree keys set per row; ``--set`` adds overrides (e.g. fewer
epochs on CPU). A table goes to stdout, JSON to ``--out`` after every row.

    python benchmarks/tree_throughput.py                                  # defaults for the device
    python benchmarks/tree_throughput.py --envs 8 --branchings "4;4,2" --repeats 2 \\
        --set ppo.num_steps=4 ppo.num_epochs=1 ppo.num_minibatches=1      # a quick CPU check
"""

from __future__ import annotations

import argparse
import copy
import json
import pathlib
import sys
import time
import traceback
from typing import Any

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
from _common import (  # noqa: E402
    FORCE_HELP,
    Precompiler,
    _actions,
    claim_out,
    header,
    on_accelerator,
    parse_ints,
    parse_names,
    table,
    write_json,
)

import tasks  # noqa: E402
from stmax_mjx import config  # noqa: E402
from stmax_mjx.ppo import PPO  # noqa: E402
from stmax_mjx.train import device_peak_bytes, enable_compile_cache  # noqa: E402
from stmax_mjx.tree import TreeShape  # noqa: E402
from tasks.base import mjx  # noqa: E402

DEFAULT_BRANCHINGS = "16;16,4;16,4,2;16,4,2,2;64,4"
DEFAULT_MAX_WIDTHS = "0,64"
GPU_ENVS, CPU_ENVS = 1024, 8

COLUMNS = (
    ("task", "task", ""),
    ("depth", "d", "d"),
    ("branching", "branching", ""),
    ("max_width", "max width", "d"),
    ("envs", "E", "d"),
    ("edges", "edges/decision", "d"),
    ("tree_eps", "tree edges/s", ",.0f"),
    ("task_eps", "task step edges/s", ",.0f"),
    ("mjx_eps", "bare mjx edges/s", ",.0f"),
    ("ratio", "ratio", ".3f"),
    ("nested_ratio", "ratio, vmapped step", ".3f"),
    ("task_ratio", "task step ratio", ".3f"),
    ("train_dps", "train decisions/s", ",.0f"),
    ("expand_bytes", "expand MiB", ".2f"),
    ("iteration_bytes", "iteration MiB", ".1f"),
    ("device_peak_bytes", "device peak MiB", ".1f"),
)


def _compile(fn, args) -> tuple[Any, float, int | None]:
    """(compiled, compile seconds, bytes of XLA's memory estimate or None)."""
    t0 = time.perf_counter()
    compiled = fn.lower(*args).compile()
    seconds = time.perf_counter() - t0
    try:
        m = compiled.memory_analysis()
        nbytes = int(m.argument_size_in_bytes + m.output_size_in_bytes + m.temp_size_in_bytes
                     - m.alias_size_in_bytes)
    except Exception:  # not every backend / version has it
        nbytes = None
    return compiled, seconds, nbytes


def _time(compiled: dict[str, Any], args: dict[str, tuple], repeats: int) -> dict[str, float]:
    """Best seconds of each compiled function, the timed runs interleaved (after a warm-up)."""
    for label, fn in compiled.items():
        jax.block_until_ready(fn(*args[label]))
    best = {label: float("inf") for label in compiled}
    for _ in range(repeats):
        for label, fn in compiled.items():
            t0 = time.perf_counter()
            jax.block_until_ready(fn(*args[label]))
            best[label] = min(best[label], time.perf_counter() - t0)
    return best


def _levels(task: tasks.Task, shape: TreeShape, step, states, key, n_envs: int):
    """The tree's levels without the tree: copy every node ``b_l`` times, ``step`` the whole batch
    under random controls, keep the first ``max_width`` nodes of every env where the tree prunes."""
    width = 1
    for level, b in enumerate(shape.branching):
        states = jax.tree.map(lambda x, b=b: jnp.repeat(x, b, axis=0), states)
        n = n_envs * width * b
        states = step(states, _actions(task, jax.random.fold_in(key, level), n))
        width = shape.widths()[level]
        if width * n_envs < n:
            states = jax.tree.map(lambda x, m=n // n_envs, w=width: x.reshape((n_envs, m) + x.shape[1:])
                                  [:, :w].reshape((n_envs * w,) + x.shape[1:]), states)
    return states


def bare_physics(task: tasks.Task, shape: TreeShape):
    """``f(root data (E,), key)``: the tree's levels as plain batched ``mjx.step`` (see the module
    docstring)."""
    model = task.model
    physics = jax.vmap(lambda d: mjx.step(model, d))

    def step(d, ctrl):
        d = d.replace(ctrl=ctrl.astype(d.ctrl.dtype))
        return jax.lax.scan(lambda x, _: (physics(x), None), d, length=task.n_substeps)[0]

    def run(data, key):
        d = _levels(task, shape, step, data, key, data.qpos.shape[0])
        return d.qpos.sum()

    return jax.jit(run)


def task_levels(task: tasks.Task, shape: TreeShape):
    """``f(root states (E,), key)``: the tree's levels as plain batched ``task.step`` (physics plus
    the task layer: observation, reward, termination), random actions, no network or tree."""
    step = jax.vmap(task.step)

    def run(states, key):
        s = _levels(task, shape, step, states, key, states.obs.shape[0])
        return s.obs.sum() + s.reward.sum() + s.done.sum()  # keep every output live

    return jax.jit(run)


def _config(name: str, envs: int, overrides: list[str], tree: dict[str, Any]) -> config.Config:
    preset = "gpu" if on_accelerator() else "cpu"
    items = [f"env.num_envs={envs}", "eval.every=0", *overrides]
    items += [f"tree.{k}={v}" for k, v in tree.items()]
    return config.load(name, overrides=items, preset=preset)


def row_functions(name: str, branching: tuple[int, ...], max_width: int, envs: int,
                  overrides: list[str], train: bool, split: bool = True, concrete: bool = True
                  ) -> tuple[dict[str, Any], PPO, dict[str, tuple[Any, tuple]]]:
    """(row description, PPO, ``{label: (jitted function, args)}``) of one row; ``split=False``
    leaves out the task-step and vmapped-step variants; ``concrete=False`` gives abstract
    arguments (for compiling only)."""
    depth = len(branching)
    tree = {"depth": depth, "max_width": max_width,
            "branching": "[" + ",".join(map(str, branching)) + "]"} if depth else {"depth": 0}
    cfg = _config(name, envs, overrides, tree)
    ppo = PPO(cfg)
    init = jax.jit(ppo.init)
    key0 = jax.random.key(0)
    ts = jax.block_until_ready(init(key0)) if concrete else jax.eval_shape(init, key0)
    task = ppo.task
    row: dict[str, Any] = {"task": name, "depth": depth, "branching": list(branching),
                           "max_width": max_width, "envs": envs, "n_substeps": task.n_substeps,
                           "behaviour": cfg.tree.behaviour, "leaf": cfg.tree.leaf}
    fns: dict[str, tuple[Any, tuple]] = {}
    if depth:
        shape = ppo.policy.shape
        row.update(edges=shape.edges, widths=list(shape.widths()), leaves=shape.num_leaves,
                   physics_steps_per_decision=(shape.edges + 1) * task.n_substeps)
        states, key = ts.env.env, jax.random.key(1)
        fns["tree"] = (jax.jit(ppo.policy.expand), (ts.params, ts.obs_stats, states, key))
        if split:
            nested = copy.copy(ppo.policy)
            nested.node_step = jax.vmap(task.step)
            fns["nested"] = (jax.jit(nested.expand), fns["tree"][1])
            fns["task"] = (task_levels(task, shape), (states, key))
        fns["mjx"] = (bare_physics(task, shape), (states.data, key))
    if train:
        fns["it"] = (jax.jit(ppo.iteration), (ts,))
    return row, ppo, fns


def compile_row(*row_args) -> dict[str, Any]:
    """Compile one row's functions (nothing runs): seconds and XLA memory estimate of each."""
    _, _, fns = row_functions(*row_args, concrete=False)
    out: dict[str, Any] = {"compile_s": {}, "bytes": {}}
    for label, (fn, args) in fns.items():
        _, out["compile_s"][label], out["bytes"][label] = _compile(fn, args)
    return out


def bench_row(name: str, branching: tuple[int, ...], max_width: int, envs: int, repeats: int,
              overrides: list[str], train: bool, precompiled: dict[str, Any] | None = None,
              split: bool = True) -> dict[str, Any]:
    row, ppo, fns = row_functions(name, branching, max_width, envs, overrides, train, split)
    compiled, seconds, nbytes = {}, {}, {}
    for label, (fn, args) in fns.items():
        compiled[label], seconds[label], nbytes[label] = _compile(fn, args)
    if precompiled and "error" not in precompiled:  # compiled by a child; here it was a cache load
        row["load_s"] = seconds
        seconds = {**seconds, **precompiled["compile_s"]}
    args = {label: a for label, (_, a) in fns.items()}
    if row["depth"]:
        labels = [k for k in ("tree", "nested", "task", "mjx") if k in compiled]
        best = _time({k: compiled[k] for k in labels}, args, repeats)
        edges = envs * row["edges"]
        row.update(tree_eps=edges / best["tree"], mjx_eps=edges / best["mjx"],
                   ratio=best["mjx"] / best["tree"], tree_best_s=best["tree"],
                   mjx_best_s=best["mjx"], expand_compile_s=seconds["tree"],
                   mjx_compile_s=seconds["mjx"], expand_bytes=nbytes["tree"],
                   mjx_bytes=nbytes["mjx"])
        if "nested" in best:
            row.update(nested_ratio=best["mjx"] / best["nested"], nested_best_s=best["nested"])
        if "task" in best:
            row.update(task_eps=edges / best["task"], task_ratio=best["mjx"] / best["task"],
                       task_best_s=best["task"], task_compile_s=seconds["task"],
                       task_bytes=nbytes["task"])
    if train:
        best = _time({"it": compiled["it"]}, args, repeats)["it"]
        decisions = envs * ppo.cfg.ppo.num_steps
        row.update(train_dps=decisions / best, train_best_s=best, train_compile_s=seconds["it"],
                   iteration_bytes=nbytes["it"], num_steps=ppo.cfg.ppo.num_steps,
                   num_epochs=ppo.cfg.ppo.num_epochs, num_minibatches=ppo.cfg.ppo.num_minibatches)
    row["device_peak_bytes"] = device_peak_bytes()
    return row


def _parse_branchings(text: str) -> list[tuple[int, ...]]:
    return [tuple(parse_ints(part)) for part in text.split(";") if part.strip()]


def _show(row: dict[str, Any]) -> dict[str, Any]:
    out = dict(row)
    out["branching"] = "x".join(map(str, row.get("branching", []))) or "-"
    for k in ("expand_bytes", "iteration_bytes", "device_peak_bytes"):
        if out.get(k) is not None:
            out[k] = out[k] / 2**20
    return out


def main(argv: list[str] | None = None) -> int:
    from stmax_mjx import runtime

    runtime.setup()  # before anything is lowered (see stmax_mjx/runtime.py)
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--tasks", default="cartpole-swingup", help="comma-separated task names, or all")
    p.add_argument("--envs", type=int, default=None,
                   help=f"root states E (default {GPU_ENVS} on an accelerator, {CPU_ENVS} on CPU)")
    p.add_argument("--branchings", default=DEFAULT_BRANCHINGS,
                   help=f"tree shapes, ';'-separated, each comma-separated (default {DEFAULT_BRANCHINGS})")
    p.add_argument("--max-widths", default=DEFAULT_MAX_WIDTHS,
                   help="pruning widths to try per shape (0: none; a width that changes nothing or is "
                        f"below K is skipped; default {DEFAULT_MAX_WIDTHS})")
    p.add_argument("--repeats", type=int, default=5, help="timed runs of each (the best is reported)")
    p.add_argument("--no-train", action="store_true", help="skip the training iterations")
    p.add_argument("--no-split", action="store_true",
                   help="time only the expansion against bare physics (no task-step or vmapped-step "
                        "variants: half the compiles)")
    p.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE",
                   help="config overrides for every row, e.g. ppo.num_epochs=2")
    p.add_argument("--out", type=pathlib.Path, default=None,
                   help="JSON file (default: benchmarks/results/tree_throughput-<device>.json)")
    p.add_argument("--force", action="store_true", help=FORCE_HELP)
    p.add_argument("--compile-cache", metavar="DIR", help="JAX persistent compilation cache directory")
    p.add_argument("--precompile", type=int, default=0, metavar="N",
                   help="compile the rows ahead in N child processes while earlier rows are timed "
                        "(needs --compile-cache); compile seconds are then the children's")
    p.add_argument("--compile-only", action="store_true",
                   help="with --precompile: fill the cache for the rows, time nothing")
    p.add_argument("--compile-row", type=int, help=argparse.SUPPRESS)  # child of --precompile
    args = p.parse_args(argv)
    if args.precompile and not args.compile_cache:
        p.error("--precompile needs --compile-cache DIR")
    if args.compile_cache:
        enable_compile_cache(args.compile_cache)

    names = parse_names(args.tasks, tasks.names())
    envs = args.envs or (GPU_ENVS if on_accelerator() else CPU_ENVS)
    branchings = _parse_branchings(args.branchings)
    widths = parse_ints(args.max_widths)
    out = claim_out(args, "tree_throughput")
    payload = {**header(argv), "envs": envs, "repeats": args.repeats, "overrides": args.set,
               "rows": []}
    print(f"device: {payload['device']}  envs: {envs}  repeats: {args.repeats}", flush=True)

    jobs: list[tuple[str, tuple[int, ...], int]] = []
    for name in names:
        if not args.no_train:
            jobs.append((name, (), 0))  # plain PPO reference
        for b in branchings:
            seen = set()
            for w in widths:
                if w and w < b[0]:
                    continue
                shape = TreeShape(b, max_width=w).widths()
                if shape in seen:
                    continue
                seen.add(shape)
                jobs.append((name, b, w))

    if args.compile_row is not None:  # a --precompile child: compile one row, print the seconds
        name, b, w = jobs[args.compile_row]
        print(json.dumps(compile_row(name, b, w, envs, args.set, not args.no_train,
                                     not args.no_split)))
        return 0
    pre = None
    if args.precompile:
        argv_ = sys.argv[1:] if argv is None else list(argv)
        argv_ = [a for a in argv_ if a != "--compile-only"]
        pre = Precompiler([[sys.executable, __file__, *argv_, "--compile-row", str(i)]
                           for i in range(len(jobs))], args.precompile)
        if args.compile_only:
            for i, job in enumerate(jobs):
                print(f"precompiled {job}: {pre.wait(i)}", flush=True)
            return 0

    for i, (name, b, w) in enumerate(jobs):
        label = f"{name} branching {list(b)} max_width {w}"
        try:
            precompiled = pre.wait(i) if pre else None
            if precompiled and "error" in precompiled:
                print(f"{label}: {precompiled['error']}", flush=True)
            row = bench_row(name, b, w, envs, args.repeats, args.set, not args.no_train, precompiled,
                            not args.no_split)
        except Exception as e:  # a failing row is recorded and the run goes on
            traceback.print_exc()
            row = {"task": name, "depth": len(b), "branching": list(b), "max_width": w,
                   "envs": envs, "error": f"{type(e).__name__}: {e}"}
        payload["rows"].append(row)
        write_json(out, payload)
        if "error" in row:
            print(f"{label}: ERROR {row['error']}", flush=True)
            continue
        parts = [label + ":"]
        if "ratio" in row:
            parts.append(f"tree {row['tree_eps']:,.0f} edges/s, bare mjx {row['mjx_eps']:,.0f}, "
                         f"ratio {row['ratio']:.3f}")
            if "nested_ratio" in row:
                parts.append(f"(vmapped step {row['nested_ratio']:.3f}, "
                             f"task step {row['task_ratio']:.3f})")
        if "train_dps" in row:
            parts.append(f"train {row['train_dps']:,.0f} decisions/s")
        print("  ".join(parts), flush=True)

    if pre:
        pre.close()
    print()
    print(table([_show(r) for r in payload["rows"] if "error" not in r], COLUMNS))
    errors = [r for r in payload["rows"] if "error" in r]
    for r in errors:
        print(f"ERROR {r['task']} branching {r['branching']} max_width {r['max_width']}: {r['error']}")
    print(f"\nwrote {out}")
    return 1 if errors else 0


if __name__ == "__main__":
    sys.exit(main())
