"""Test configuration: JAX's persistent compilation cache (tests only; the library sets no flags)."""

from __future__ import annotations

import os
import pathlib

import jax
import pytest

_DEFAULT = pathlib.Path(__file__).parents[1] / ".jax_cache"
_CACHE = pathlib.Path(os.environ.get("STMAX_TEST_JAX_CACHE", _DEFAULT))
_CACHE.mkdir(parents=True, exist_ok=True)
jax.config.update("jax_compilation_cache_dir", str(_CACHE))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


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
