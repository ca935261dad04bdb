"""gymnasium's ``check_env`` on the gymnasium environment of each task, with what each one costs.

For every task, in one process and in order: ``gymnasium.make("stmax/<task>-v0")`` (rendering with
``rgb_array`` where an offscreen GL context can be made, as tests/test_gym.py does), the first
``reset`` (its compilation included), the first ``step`` (likewise), then
``gymnasium.utils.env_checker.check_env`` on the same environment (the compiled functions are
shared by every environment of a task). Each row gives those times, the whole, and ``passed`` or
the checker's error. Table on stdout, JSON rewritten after each row.

``--test-xla-flags`` compiles as the test suite does (tests/conftest.py: LLVM at -O0, the older
loop emitters), so the times are what a ``check_env`` test of the task adds to the suite;
``--compile-cache DIR`` keeps compiled functions in JAX's persistent cache there, as the suite does
(tasks whose functions compile to the same program, e.g. the three humanoid tasks, then compile
once). Without it nothing is cached.

    python benchmarks/gym_check_env.py --tasks fish-swim,humanoid-run
    python benchmarks/gym_check_env.py --test-xla-flags --compile-cache /tmp/cold_cache_$$ \\
        --out benchmarks/results/cpu/gym_check_env-DATE.json
"""

from __future__ import annotations

import argparse
import os
import pathlib
import sys
import time
import traceback
import warnings

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

# The flags of tests/conftest.py; set before JAX creates its CPU client.
TEST_XLA_FLAGS = "--xla_backend_optimization_level=0 --xla_cpu_use_fusion_emitters=false"

COLUMNS = (
    ("task", "task", ""),
    ("result", "check_env", ""),
    ("make_s", "make (s)", ".1f"),
    ("first_reset_s", "first reset (s)", ".1f"),
    ("first_step_s", "first step (s)", ".1f"),
    ("check_env_s", "check_env (s)", ".1f"),
    ("total_s", "total (s)", ".1f"),
)


def _gl_error() -> str | None:
    import mujoco

    try:
        m = mujoco.MjModel.from_xml_string("<mujoco><worldbody/></mujoco>")
        mujoco.Renderer(m, 8, 8).close()
    except Exception as e:  # any failure: no usable GL backend
        return f"{type(e).__name__}: {e}"
    return None


def check_row(name: str, render: bool) -> dict:
    import gymnasium
    import numpy as np
    from gymnasium.utils.env_checker import check_env

    import tasks.gym as tgym

    row: dict = {"task": name, "render_check": render}
    t0 = time.perf_counter()
    env = gymnasium.make(tgym.env_id(name), render_mode="rgb_array" if render else None).unwrapped
    t1 = time.perf_counter()
    env.reset(seed=0)
    t2 = time.perf_counter()
    env.step(np.zeros(env.action_space.shape, np.float32))
    t3 = time.perf_counter()
    try:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=".*infinity.*")  # the obs box is unbounded
            check_env(env, skip_render_check=not render)
        row["result"] = "passed"
    except Exception as e:  # the checker's finding is the row's result
        row["result"] = "failed"
        row["error"] = f"{type(e).__name__}: {e}"
    t4 = time.perf_counter()
    env.close()
    row.update(make_s=t1 - t0, first_reset_s=t2 - t1, first_step_s=t3 - t2, check_env_s=t4 - t3,
               total_s=t4 - t0)
    return row


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--tasks", default="all", help="comma-separated task names (default: all)")
    p.add_argument("--test-xla-flags", action="store_true",
                   help=f"compile as the test suite does (XLA_FLAGS += {TEST_XLA_FLAGS!r})")
    p.add_argument("--compile-cache", type=pathlib.Path, default=None,
                   help="JAX persistent compilation cache folder (default: none)")
    p.add_argument("--no-render", action="store_true", help="skip the checker's render check")
    p.add_argument("--out", type=pathlib.Path, default=None,
                   help="JSON path (default: benchmarks/results/gym_check_env-<device>.json)")
    p.add_argument("--force", action="store_true",
                   help="overwrite --out where it exists (without it an existing file is refused)")
    args = p.parse_args(argv)
    if args.test_xla_flags:
        os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {TEST_XLA_FLAGS}".strip()
    from stmax_mjx import runtime

    runtime.setup()  # MUJOCO_GL (before mujoco is imported) and the rest (see stmax_mjx/runtime.py)
    import jax
    from _common import claim_out, finish, header, parse_names, write_json

    import tasks

    if args.compile_cache is not None:
        from stmax_mjx.train import enable_compile_cache

        enable_compile_cache(args.compile_cache)
        # as tests/conftest.py: entries that took at least 0.5 s to compile
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    names = parse_names(args.tasks, tasks.names())
    gl = None if args.no_render else _gl_error()
    render = not args.no_render and gl is None
    out = claim_out(args, "gym_check_env")
    payload = {**header(argv), "xla_flags": os.environ.get("XLA_FLAGS", ""),
               "compile_cache": args.compile_cache is not None, "render_check": render,
               **({"no_render_because": gl} if gl else {}), "rows": []}
    for name in names:
        print(f"{name} ...", flush=True)
        try:
            row = check_row(name, render)
        except Exception as e:  # a task that cannot even be made or stepped is a row, not a crash
            traceback.print_exc()
            row = {"task": name, "result": "error", "error": f"{type(e).__name__}: {e}"}
        payload["rows"].append(row)
        write_json(out, payload)
    return finish(payload, COLUMNS, out, label=lambda r: r["task"])


if __name__ == "__main__":
    sys.exit(main())
