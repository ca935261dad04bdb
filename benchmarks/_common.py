"""Shared helpers of the benchmarks: scanned rollouts, timing, device naming, JSON output."""

from __future__ import annotations

import datetime
import json
import os
import pathlib
import platform
import re
import shlex
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import jax
import jax.numpy as jnp

from stmax_mjx import runtime

# Every benchmark imports this module before the library: MuJoCo reads MUJOCO_GL when it is first
# imported, so the entry points' headless default is set here (the rest of `runtime.setup` runs in
# each script's main).
runtime.default_headless_gl()

from tasks.base import Task, mjx  # noqa: E402

RESULTS = pathlib.Path(__file__).parent / "results"
GPU_BATCH_SIZES = (1024, 4096, 16384, 65536)
CPU_BATCH_SIZES = (256, 1024)


def device_kind() -> str:
    return jax.devices()[0].device_kind


def on_accelerator() -> bool:
    return jax.devices()[0].platform != "cpu"


def device_slug() -> str:
    """The device kind as a file-name part, e.g. ``cpu`` or ``nvidia-h100-80gb-hbm3``."""
    return re.sub(r"[^a-z0-9]+", "-", device_kind().lower()).strip("-")


def parse_ints(text: str) -> list[int]:
    return [int(x) for x in text.split(",") if x.strip()]


def parse_names(text: str | None, known: Sequence[str]) -> list[str]:
    if not text or text == "all":
        return list(known)
    names = [x.strip() for x in text.split(",") if x.strip()]
    unknown = [n for n in names if n not in known]
    if unknown:
        raise SystemExit(f"unknown tasks {unknown}; known: {', '.join(known)}")
    return names


def initial_states(task: Task, batch: int, seed: int = 0):
    """(batch,) fresh `State`s of ``task``."""
    keys = jax.random.split(jax.random.key(seed), batch)
    return jax.block_until_ready(jax.jit(jax.vmap(task.reset))(keys))


def _actions(task: Task, key: jax.Array, batch: int) -> jax.Array:
    lo = jnp.where(jnp.isfinite(task.action_low), task.action_low, -1.0)
    hi = jnp.where(jnp.isfinite(task.action_high), task.action_high, 1.0)
    return jax.random.uniform(key, (batch, task.action_size), minval=lo, maxval=hi)


def task_rollout(task: Task, steps: int) -> Callable:
    """``f(states, key) -> states``: ``steps`` batched `Task.step`s, random actions, one jit."""
    step = jax.vmap(task.step)

    def rollout(states, key):
        batch = states.step.shape[0]

        def body(s, k):
            return step(s, _actions(task, k, batch)), None

        return jax.lax.scan(body, states, jax.random.split(key, steps))[0]

    return jax.jit(rollout)


def mjx_rollout(task: Task, steps: int) -> Callable:
    """``f(data, key) -> data``: the same actions, each held for ``n_substeps`` plain ``mjx.step``s
    of ``task.model`` (the physics `Task.step` does, without its observation, reward and checks)."""
    model = task.model
    physics = jax.vmap(lambda d: mjx.step(model, d))

    def rollout(data, key):
        batch = data.qpos.shape[0]

        def body(d, k):
            d = d.replace(ctrl=_actions(task, k, batch).astype(d.ctrl.dtype))
            d = jax.lax.scan(lambda x, _: (physics(x), None), d, length=task.n_substeps)[0]
            return d, None

        return jax.lax.scan(body, data, jax.random.split(key, steps))[0]

    return jax.jit(rollout)


def measure(fns: dict[str, tuple[Callable, tuple]], repeats: int,
            compiled: dict[str, Any] | None = None) -> dict[str, dict[str, float]]:
    """Time several jitted functions ``{label: (fn, args)}`` against each other.

    Each is compiled (timed separately) and run once to warm up; then the timed runs are
    interleaved (a, b, a, b, ...) so that load from other processes hits all of them alike. Returns,
    per label, compile seconds and the best and median run seconds (the best is the least disturbed
    by a shared machine; the tables use it). ``compiled``, if given, receives the compiled
    functions (to run them again without compiling).
    """
    compiled = {} if compiled is None else compiled
    out: dict[str, dict[str, float]] = {}
    for label, (fn, args) in fns.items():
        t0 = time.perf_counter()
        compiled[label] = fn.lower(*args).compile()
        out[label] = {"compile_s": time.perf_counter() - t0}
        jax.block_until_ready(compiled[label](*args))  # warm-up
    times: dict[str, list[float]] = {label: [] for label in fns}
    for _ in range(repeats):
        for label, (_, args) in fns.items():
            t0 = time.perf_counter()
            jax.block_until_ready(compiled[label](*args))
            times[label].append(time.perf_counter() - t0)
    for label, ts in times.items():
        ts.sort()
        out[label].update(best_s=ts[0], median_s=ts[len(ts) // 2])
    return out


def host_cpu() -> str:
    """This process's CPU cores and model, e.g. ``2-core AMD EPYC``."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    model = platform.processor() or platform.machine()
    try:
        for line in pathlib.Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{cores}-core {model}"


def header(argv: Sequence[str] | None) -> dict[str, Any]:
    argv = sys.argv[1:] if argv is None else list(argv)
    return {
        "device": device_kind(),
        "host": host_cpu(),
        "platform": jax.devices()[0].platform,
        "device_count": jax.device_count(),
        "jax": jax.__version__,
        "python": platform.python_version(),
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "command": " ".join(["python", sys.argv[0], *map(shlex.quote, argv)]),
    }


FORCE_HELP = "overwrite --out where it exists (without it an existing file is refused)"


def claim_out(args: Any, name: str) -> pathlib.Path:
    """The JSON a benchmark is about to write: ``args.out``, else ``RESULTS/<name>-<device>.json``;
    refused (SystemExit, before any work) where it exists and ``args.force`` is off, so that
    earlier results are never overwritten unasked."""
    path = args.out or RESULTS / f"{name}-{device_slug()}.json"
    if path.exists() and not args.force:
        raise SystemExit(f"{path} exists: pass --force to overwrite it, or choose another --out")
    return path


def write_json(path: pathlib.Path, payload: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(payload, indent=2) + "\n")
    tmp.replace(path)


def table(rows: Sequence[dict[str, Any]], columns: Sequence[tuple[str, str, str]]) -> str:
    """Markdown table of ``rows``; ``columns`` are (key, title, format spec)."""
    head = "| " + " | ".join(t for _, t, _ in columns) + " |"
    rule = "|" + "|".join("---" for _ in columns) + "|"
    lines = [head, rule]
    for r in rows:
        cells = []
        for key, _, fmt in columns:
            v = r.get(key)
            cells.append("" if v is None else format(v, fmt) if fmt else str(v))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def finish(payload: dict[str, Any], columns: Sequence[tuple[str, str, str]], out: pathlib.Path,
           label: Callable[[dict[str, Any]], str]) -> int:
    """Print the table of the rows without errors, then each error (``label(row)`` names it), then
    where the JSON went; exit code 1 if any row failed."""
    print()
    print(table([r for r in payload["rows"] if "error" not in r], columns))
    errors = [r for r in payload["rows"] if "error" in r]
    for r in errors:
        print(f"ERROR {label(r)}: {r['error']}")
    print(f"\nwrote {out}")
    return 1 if errors else 0


class Precompiler:
    """Compile ahead of use in child processes, ``workers`` at a time, into JAX's persistent
    compilation cache (`stmax_mjx.train.enable_compile_cache`).

    Each command is a child process that compiles one job's functions without running them and
    prints a JSON object as its last line of stdout (compile seconds). The jobs start in order, so
    the parent can go through them in the same order: `wait(i)` blocks until job ``i``'s child has
    finished, and the parent's own compile of that job then loads it from the cache, while the
    children of later jobs go on compiling. Compiling is mostly CPU work (XLA; a little GPU
    autotuning), so it overlaps with the parent's device work; the children do not preallocate
    device memory.
    """

    def __init__(self, commands: Sequence[Sequence[str]], workers: int):
        self._env = {**os.environ, "XLA_PYTHON_CLIENT_PREALLOCATE": "false"}
        self._pool = ThreadPoolExecutor(max(1, workers))
        self._futures = [self._pool.submit(self._run, list(c)) for c in commands]

    def _run(self, command: list[str]) -> dict[str, Any]:
        t0 = time.perf_counter()
        p = subprocess.run(command, capture_output=True, text=True, env=self._env)
        wall = time.perf_counter() - t0
        lines = p.stdout.strip().splitlines()
        if p.returncode == 0 and lines:
            try:
                return {**json.loads(lines[-1]), "precompile_wall_s": wall}
            except json.JSONDecodeError:
                pass
        tail = "\n".join(p.stderr.strip().splitlines()[-5:])
        return {"error": f"precompile exited {p.returncode}: {tail}", "precompile_wall_s": wall}

    def wait(self, i: int) -> dict[str, Any]:
        """Job ``i``'s result: its child's JSON (plus ``precompile_wall_s``), or ``{"error": ...}``
        (the parent then simply compiles it itself)."""
        return self._futures[i].result()

    def close(self) -> None:
        self._pool.shutdown(wait=False, cancel_futures=True)
