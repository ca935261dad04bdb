"""Test configuration (tests only; the library sets no flags): JAX's persistent compilation cache,
and XLA:CPU compiling with less optimisation.

Compiling dominates the suite's time on a 2-core CPU (an MJX step is about 10 s to compile, its run
milliseconds). ``--xla_backend_optimization_level=0`` (LLVM at -O0) and the older loop emitters
(``--xla_cpu_use_fusion_emitters=false``) compile a cartpole rollout in 6.5 s instead of 11.8 s on
this machine, and run it about 1.3x slower. Arithmetic stays IEEE float32 either way (XLA:CPU's
fast math is off by default); results differ from the optimised build's in the last bits only.
``STMAX_TEST_OPTIMISED=1`` compiles as the library does (e.g. to measure a task's
``divergence_tolerance`` under both builds, docs/extending.md).
"""

from __future__ import annotations

import json
import os
import pathlib
import subprocess
import sys

# Before JAX creates its CPU client (importing jax does not).
_FAST_COMPILE = "--xla_backend_optimization_level=0 --xla_cpu_use_fusion_emitters=false"
if os.environ.get("STMAX_TEST_OPTIMISED") != "1":
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {_FAST_COMPILE}".strip()

import jax  # noqa: E402
import pytest  # noqa: E402

_DEFAULT = pathlib.Path(__file__).parents[1] / ".jax_cache"
_CACHE = pathlib.Path(os.environ.get("STMAX_TEST_JAX_CACHE", _DEFAULT))
_CACHE.mkdir(parents=True, exist_ok=True)
jax.config.update("jax_compilation_cache_dir", str(_CACHE))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)

from stmax_mjx import runtime  # noqa: E402

runtime.setup()  # as the library's entry points do (see stmax_mjx/runtime.py)


@pytest.fixture(scope="module")
def no_cache_writes():
    """Compile without writing to the persistent cache (reads still hit it).

    Serialising some of the tree-expansion executables for the cache has crashed the process
    (segfault inside XLA:CPU's ``executable.serialize()``) late in a full, cold-cache run of the suite,
    never when the same tests run alone; the tree tests therefore do not write cache entries.
    """
    before = jax.config.jax_persistent_cache_min_compile_time_secs
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1e9)
    yield
    jax.config.update("jax_persistent_cache_min_compile_time_secs", before)


# Test files whose child processes run the simulated-device trainings of tests/multidevice_runs.py:
# one worker runs them all (`pytest_collection_modifyitems`), so that the child runs once.
MULTIDEVICE = ("test_sharding.py", "test_distributed.py")


# The groups that take longest on a 2-core machine, longest first (from ``--durations=0`` of a
# cold-cache run): scheduled first, they do not end the run on one worker while the other idles.
LONGEST_FIRST = ("multidevice", "test_task_initial_states.py", "test_eval_record.py",
                 "test_task_parity.py", "test_train.py", "test_held_edges.py", "test_gym.py",
                 "test_softtreemax.py", "test_tree.py", "test_estimators.py", "test_export.py")


def _group(item) -> str:
    name = item.path.name
    return "multidevice" if name in MULTIDEVICE else name


def pytest_collection_modifyitems(config, items):
    """Under pytest-xdist's ``--dist loadgroup`` (pyproject.toml) every test file is one group, run
    whole by one worker (as ``--dist loadfile`` would), except that the `MULTIDEVICE` files form one
    group together: the worker that runs them shares the `multidevice` fixture between them. The
    groups go to the workers in the order of `LONGEST_FIRST`, then in collection order
    (``--no-loadscope-reorder``: xdist would order them by their number of tests)."""
    rank = {g: i for i, g in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(_group(item), len(rank)))  # stable: files keep their order
    for item in items:
        item.add_marker(pytest.mark.xdist_group(_group(item)))


@pytest.fixture(scope="session")
def multidevice(tmp_path_factory):
    """(OUT_DIR, runs.json) of tests/multidevice_runs.py, run once per worker as a child process
    with 4 simulated CPU devices and this run's persistent compilation cache."""
    out = tmp_path_factory.mktemp("multidevice")
    root = pathlib.Path(__file__).resolve().parents[1]
    env = {**os.environ, "PYTHONPATH": str(root), "STMAX_TEST_JAX_CACHE": str(_CACHE)}
    env.pop("XLA_FLAGS", None)  # the child sets its own (this process's include no device count)
    p = subprocess.run([sys.executable, "-m", "tests.multidevice_runs", str(out)], cwd=root,
                       env=env, capture_output=True, text=True)
    assert p.returncode == 0, p.stderr[-3000:]
    return out, json.loads((out / "runs.json").read_text())
