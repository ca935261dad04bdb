"""The process-wide set-up of the library, in one function: `setup`.

Importing any module of `stmax_mjx` or `tasks` changes no global state (no environment variable, no
JAX setting, no lowering rule, no MJX function; tests/test_imports.py checks it). Everything the
library needs set process-wide is done by `setup`, idempotent and cheap to call again:

1. ``MUJOCO_GL=egl`` (headless rendering for `stmax record` and the gymnasium front-end's
   ``render``) where the variable is unset, libEGL loads and ``mujoco`` is not imported yet: MuJoCo
   reads the variable once, when it is first imported. Where libEGL does not load (e.g. a GPU server
   without the EGL packages) ``MUJOCO_GL=egl`` would make ``import mujoco`` itself fail, so it stays
   unset: training and evaluation need no OpenGL, and `stmax record` then says which backend is
   missing (`stmax_mjx.record.ensure_gl_backend`). A user's own ``MUJOCO_GL`` is kept.
2. The small-matrix Cholesky and triangular-solve lowerings (`tasks.small_linalg.install_from_env`:
   on the CPU unless ``STMAX_SMALL_LINALG=0``, on CUDA too with ``STMAX_SMALL_LINALG=1``), before
   any task step is lowered.
3. MuJoCo's contact geometry where MJX's differs (`tasks.mjx_contacts.install`), before any
   collision is traced.

Who calls it: every entry point, once, first: the ``stmax`` command (`stmax_mjx.cli.main`), each
benchmark script (`benchmarks/`), the gymnasium environments (`tasks.gym.TaskEnv` and
`TaskVectorEnv`, when one is constructed) and the tests (tests/conftest.py). The library functions
that compile task physics for a user of the Python API call it too, so that they compute what the
entry points compute without one: `stmax_mjx.train.Trainer` (hence `train`) and
`stmax_mjx.evaluate.load_policy`. Lower-level code (``tasks.load(...)`` and its `Task.step`,
`stmax_mjx.ppo.PPO`, the variance measurement, ...) does not: code that compiles task steps itself
calls ``stmax_mjx.runtime.setup()`` first (without it MJX's own contact geometry and JAX's own
linear algebra are traced).
"""

from __future__ import annotations

import os
import sys

DEFAULT_GL = "egl"  # the headless OpenGL backend chosen where MUJOCO_GL is unset


def default_headless_gl() -> None:
    """``MUJOCO_GL=egl`` where it is unset and libEGL loads (see the module docstring)."""
    if "MUJOCO_GL" in os.environ:
        return
    import ctypes

    try:
        ctypes.CDLL("libEGL.so.1")
    except OSError:
        return
    os.environ["MUJOCO_GL"] = DEFAULT_GL


def setup() -> None:
    """Set up the process for the library (the module docstring lists what); idempotent."""
    if "mujoco" not in sys.modules:  # MuJoCo reads MUJOCO_GL at its import only
        default_headless_gl()
    from tasks import mjx_contacts, small_linalg

    small_linalg.install_from_env()
    mjx_contacts.install()
