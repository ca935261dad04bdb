"""tasks.small_linalg against NumPy / JAX's own linear algebra, and inside MJX's cartpole step.

On the CPU the lowerings are in place by default (`tasks.base` installs them: jaxlib's LAPACK
Cholesky can deadlock a 2-core machine); the MJX test removes them for its reference, puts them back,
and checks that MJX's step gives the same physics through them.
"""

import itertools
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import tasks
from tasks import small_linalg


def _spd(rng, batch, n):
    m = rng.normal(size=(batch, n, n))
    return (m @ m.transpose(0, 2, 1) + n * np.eye(n)).astype(np.float32)


@pytest.mark.parametrize("n", [1, 2, 3, 5, 9])
def test_cholesky_matches_numpy(n):
    a = _spd(np.random.default_rng(n), 4, n)
    got = np.asarray(small_linalg.cholesky(jnp.asarray(a)))
    want = np.linalg.cholesky(a.astype(np.float64))
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
    assert np.all(np.triu(got, 1) == 0)


def test_cholesky_not_positive_definite_is_nan():
    a = jnp.asarray([[[1.0, 2.0], [2.0, 1.0]], [[4.0, 0.0], [0.0, 1.0]]])
    got = np.asarray(small_linalg.cholesky(a))
    assert np.isnan(got[0]).all()  # as JAX's lowering: the whole factor is NaN
    np.testing.assert_allclose(got[1], [[2.0, 0.0], [0.0, 1.0]])


@pytest.mark.parametrize("n", [1, 3, 7])
def test_triangular_solve_matches_lax(n):
    rng = np.random.default_rng(10 + n)
    # both triangles filled (only the named one may be read), a well-conditioned diagonal
    full = jnp.asarray(0.3 * rng.normal(size=(3, n, n)) + 2.0 * np.eye(n), jnp.float32)
    b = jnp.asarray(rng.normal(size=(3, n, 4)), jnp.float32)
    for left, low, tr, unit in itertools.product([True, False], repeat=4):
        rhs = b if left else jnp.swapaxes(b, -1, -2)
        kw = dict(left_side=left, lower=low, transpose_a=tr, conjugate_a=False, unit_diagonal=unit)
        got = small_linalg.triangular_solve(full, rhs, **kw)
        want = jax.lax.linalg.triangular_solve(full, rhs, **kw)
        np.testing.assert_allclose(got, want, rtol=2e-4, atol=2e-4, err_msg=str(kw))


def test_importing_tasks_installs_nothing_and_the_entry_points_do():
    """In a fresh process: importing `tasks` (and loading a task) leaves JAX's lowerings alone; the
    ``stmax`` command installs the small ones (unless STMAX_SMALL_LINALG=0)."""
    import subprocess
    import sys

    # `stmax eval` of a missing run: the entry point sets the runtime up, then refuses (no work)
    code = ("import tasks; from tasks import small_linalg; tasks.load('pendulum-swingup'); "
            "print(small_linalg.installed('cpu')); from stmax_mjx import cli; "
            "print('rc', cli.main(['eval', 'no-such-run-dir'])); print(small_linalg.installed('cpu'))")
    env = {k: v for k, v in os.environ.items() if k != "STMAX_SMALL_LINALG"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True)
    lines = out.stdout.strip().splitlines()
    assert lines[0] == "False" and lines[-2] == "rc 2" and lines[-1] == "True", out.stdout


def test_cpu_has_small_lowerings_in_the_test_session():
    """tests/conftest.py installs them as the library's entry points do (unless STMAX_SMALL_LINALG=0)."""
    if os.environ.get("STMAX_SMALL_LINALG") == "0":
        pytest.skip("STMAX_SMALL_LINALG=0")
    assert small_linalg.installed("cpu")
    text = jax.jit(jnp.linalg.cholesky).lower(jnp.eye(3)[None].repeat(4, 0)).as_text()
    assert "potrf" not in text


def test_mjx_step_through_small_lowerings():
    task = tasks.load("cartpole-swingup")
    states = jax.jit(jax.vmap(task.reset))(jax.random.split(jax.random.key(0), 4))  # eager: ~30 s op by op
    actions = jnp.linspace(-1.0, 1.0, 4)[:, None]

    def roll(s):
        step = jax.vmap(task.step)
        return jax.lax.scan(lambda s, _: (step(s, actions), None), s, length=5)[0]

    was_installed = small_linalg.installed("cpu")
    small_linalg.uninstall("cpu")
    try:
        ref_fn = jax.jit(roll)
        assert "potrf" in ref_fn.lower(states).as_text()  # JAX's own rules
        ref = ref_fn(states)
        assert small_linalg.install("cpu") and small_linalg.installed("cpu")
        fn = jax.jit(lambda s: roll(s))  # a new function: lowered with the new rules
        text = fn.lower(states).as_text()
        out = fn(states)
        small_linalg.uninstall("cpu")
        assert not small_linalg.installed("cpu")
        assert "potrf" in jax.jit(lambda s: roll(s)).lower(states).as_text()  # JAX's own rules again
    finally:
        if was_installed:
            small_linalg.install("cpu")
    assert small_linalg.installed("cpu") == was_installed
    assert "potrf" not in text and "trsm" not in text
    np.testing.assert_allclose(out.data.qpos, ref.data.qpos, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(out.obs, ref.obs, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(out.reward, ref.reward, rtol=1e-6, atol=1e-6)
