"""Tasks whose mass matrix is wider than `tasks.small_linalg.MAX_SIZE` (swimmer15: 17 degrees of
freedom, humanoid: 27): on the CPU their Cholesky factorisations and triangular solves lower to
`small_linalg`'s loops, never to jaxlib's LAPACK kernels (which can deadlock a 2-thread pool). The
loops against NumPy in float64; the tasks' physics through them: tests/test_task_parity.py."""

from __future__ import annotations

import itertools
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import tasks
from tasks import small_linalg

LARGE_TASKS = ("swimmer-swimmer15", "humanoid-stand")


def _spd(rng, batch, n):
    m = rng.normal(size=(batch, n, n))
    return (m @ m.transpose(0, 2, 1) + n * np.eye(n)).astype(np.float32)


def _needs_lowerings():
    if os.environ.get("STMAX_SMALL_LINALG") == "0":
        pytest.skip("STMAX_SMALL_LINALG=0")
    assert small_linalg.installed("cpu")


@pytest.mark.parametrize("n", [1, 17, 27])
def test_cholesky_loop_matches_numpy(n):
    a = _spd(np.random.default_rng(n), 3, n)
    got = np.asarray(jax.jit(small_linalg.cholesky_loop)(a))
    np.testing.assert_allclose(got, np.linalg.cholesky(a.astype(np.float64)), rtol=1e-5, atol=1e-5)
    assert np.all(np.triu(got, 1) == 0)


def test_cholesky_loop_not_positive_definite_is_nan():
    a = jnp.asarray([[[1.0, 2.0], [2.0, 1.0]], [[4.0, 0.0], [0.0, 1.0]]])
    got = np.asarray(small_linalg.cholesky_loop(a))
    assert np.isnan(got[0]).all()  # as JAX's lowering: the whole factor is NaN
    np.testing.assert_allclose(got[1], [[2.0, 0.0], [0.0, 1.0]])


@pytest.mark.parametrize("n", [2, 17])
def test_triangular_solve_loop_matches_numpy(n):
    rng = np.random.default_rng(20 + n)
    # both triangles filled (only the named one may be read; with unit_diagonal not the diagonal)
    full = (0.3 * rng.normal(size=(2, n, n)) + 2.0 * np.eye(n)).astype(np.float32)
    b = rng.normal(size=(2, n, 3)).astype(np.float32)
    for left, low, tr, unit in itertools.product([True, False], repeat=4):
        kw = dict(left_side=left, lower=low, transpose_a=tr, conjugate_a=False, unit_diagonal=unit)
        rhs = b if left else np.swapaxes(b, -1, -2)
        got = np.asarray(small_linalg.triangular_solve_loop(jnp.asarray(full), jnp.asarray(rhs), **kw))
        for k in range(2):
            t = (np.tril if low else np.triu)(full[k]).astype(np.float64)
            if unit:
                np.fill_diagonal(t, 1.0)
            op = t.T if tr else t
            want = np.linalg.solve(op, rhs[k]) if left else np.linalg.solve(op.T, rhs[k].T).T
            np.testing.assert_allclose(got[k], want, rtol=1e-4, atol=1e-5, err_msg=str(kw))


def test_wide_matrices_lower_to_the_loops():
    _needs_lowerings()
    n = 27
    a = _spd(np.random.default_rng(3), 4, n)
    b = np.random.default_rng(4).normal(size=(4, n)).astype(np.float32)

    def solve(a, b):
        return jax.scipy.linalg.cho_solve(jax.scipy.linalg.cho_factor(a, lower=True), b[..., None])[..., 0]

    fn = jax.jit(jax.vmap(solve))
    text = fn.lower(a, b).as_text()
    assert "lapack" not in text and "while" in text
    want = np.stack([np.linalg.solve(x.astype(np.float64), y) for x, y in zip(a, b, strict=True)])
    np.testing.assert_allclose(np.asarray(fn(a, b)), want, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("name", LARGE_TASKS)
def test_task_step_calls_no_lapack(name):
    _needs_lowerings()
    task = tasks.load(name)
    assert task.mj_model.nv > small_linalg.MAX_SIZE
    keys = jax.ShapeDtypeStruct((8,), jax.random.key(0).dtype)
    states = jax.eval_shape(jax.vmap(task.reset), keys)
    actions = jax.ShapeDtypeStruct((8, task.action_size), jnp.float32)
    text = jax.jit(jax.vmap(task.step)).lower(states, actions).as_text()
    assert "lapack" not in text
