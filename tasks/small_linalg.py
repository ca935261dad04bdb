"""Small dense Cholesky factorisations and triangular solves as plain elementwise code on GPUs.

MJX factorises the mass matrix (``smooth.factor_m``) and the Newton solver's Hessian
(``solver._update_gradient``) with ``jax.scipy.linalg.cho_factor`` / ``cho_solve``: an ``nv x nv``
matrix per env, with nv = 2 (cartpole) to 9 (walker, cheetah). On CUDA, JAX lowers these to
cuSOLVER's batched ``potrf`` and cuBLAS's batched ``trsm``: each call launches several kernels
(pointer arrays, copies, the factorisation) for matrices of a few numbers each, hundreds of times
per training iteration (`benchmarks/train_speed.py --profile` counts them).

`install` registers, for the ``cuda`` platform only, lowerings of ``cholesky_p`` and
``triangular_solve_p`` that write the factorisation and the substitutions out element by element
(unrolled over the matrix size, vectorised over the batch) when the matrix is real and at most
`MAX_SIZE` wide, so XLA fuses them into a few kernels with the code around them. Larger or complex
matrices keep JAX's own lowering. The arithmetic is the textbook algorithm's, so results agree
with cuSOLVER's to rounding. As in JAX, a matrix that is not positive definite factorises to all
NaN.

On the CPU the same lowerings are on by default, for another reason: jaxlib's LAPACK Cholesky
(``lapack_spotrf_ffi``) splits a large batch over XLA's intra-op thread pool (``ParallelBatchMap``)
and waits for the pieces from inside that pool. When XLA runs two such factorisations at once on a
2-thread pool (a 2-core machine), both threads wait and the process hangs (e.g. a depth-2 tree of
cheetah-run with 5 seeds of the CPU preset, or humanoid's task step at batch 64: both
``tf_XLAEigen`` threads in ``CholeskyFactorization`` -> ``ParallelBatchMap`` ->
``BlockingCounter::Wait``). Without a LAPACK call there is nothing to wait on. Real matrices wider
than `MAX_SIZE` (swimmer15: 17 degrees of freedom, humanoid: 27) therefore get the same algorithms
as loops on the CPU (`cholesky_loop`, `triangular_solve_loop`: one ``lax.fori_loop`` step per
column or row, vectorised over the batch and the row), whose compile time does not grow with the
size as the unrolled code's does (it grows with the cube of the size). Complex matrices keep JAX's
lowering.

Nothing is installed on import. `stmax_mjx.runtime.setup` calls `install_from_env` before MJX
physics is compiled: the ``stmax`` command, `stmax_mjx.train.Trainer`, `stmax_mjx.evaluate.load_policy`,
the gymnasium environments (`tasks.gym`), the benchmarks and the tests (tests/conftest.py) call it.
It installs ``cpu`` unless ``STMAX_SMALL_LINALG=0``, and ``cuda`` too when ``STMAX_SMALL_LINALG=1``
(off by default there: its GPU speed-up is not measured). Code that compiles task steps itself calls
it first:

    from stmax_mjx import runtime
    runtime.setup()
"""

from __future__ import annotations

import os

import jax.numpy as jnp

MAX_SIZE = 16
_installed: dict[tuple[str, object], object] = {}


def cholesky(a: jnp.ndarray) -> jnp.ndarray:
    """Lower Cholesky factor of (..., n, n) ``a`` (its lower triangle is read), zeros above the
    diagonal; all NaN where ``a`` is not positive definite."""
    n = a.shape[-1]
    L: list[list[jnp.ndarray | None]] = [[None] * n for _ in range(n)]
    ok = jnp.ones(a.shape[:-2], bool)
    for j in range(n):
        s = a[..., j, j]
        for k in range(j):
            s = s - L[j][k] * L[j][k]
        ok = ok & (s > 0)
        d = jnp.sqrt(jnp.maximum(s, 0))
        L[j][j] = d
        for i in range(j + 1, n):
            t = a[..., i, j]
            for k in range(j):
                t = t - L[i][k] * L[j][k]
            L[i][j] = t / d
    zero = jnp.zeros(a.shape[:-2], a.dtype)
    rows = [jnp.stack([L[i][j] if j <= i else zero for j in range(n)], axis=-1) for i in range(n)]
    out = jnp.stack(rows, axis=-2)
    return jnp.where(ok[..., None, None], out, jnp.nan)


def triangular_solve(a: jnp.ndarray, b: jnp.ndarray, *, left_side: bool, lower: bool,
                     transpose_a: bool, conjugate_a: bool, unit_diagonal: bool) -> jnp.ndarray:
    """``lax.linalg.triangular_solve`` for real ``a`` (..., n, n): X with op(a) X = b
    (``left_side``) or X op(a) = b, op(a) = a or a^T; only the triangle ``lower`` names is read."""
    del conjugate_a  # real
    if not left_side:  # X op(a) = b  <=>  op(a)^T X^T = b^T
        x = triangular_solve(a, jnp.swapaxes(b, -1, -2), left_side=True, lower=lower,
                             transpose_a=not transpose_a, conjugate_a=False,
                             unit_diagonal=unit_diagonal)
        return jnp.swapaxes(x, -1, -2)
    n = a.shape[-1]

    def t(i, j):  # element (i, j) of op(a)
        return a[..., j, i] if transpose_a else a[..., i, j]

    forward = lower != transpose_a  # op(a) is lower triangular
    order = range(n) if forward else range(n - 1, -1, -1)
    x: list[jnp.ndarray | None] = [None] * n
    for i in order:
        r = b[..., i, :]
        for j in (range(i) if forward else range(i + 1, n)):
            r = r - t(i, j)[..., None] * x[j]
        x[i] = r if unit_diagonal else r / t(i, i)[..., None]
    return jnp.stack(x, axis=-2)


def cholesky_loop(a: jnp.ndarray) -> jnp.ndarray:
    """`cholesky` as a loop over the columns (``lax.fori_loop``; the compiled code does not grow with
    the size): column j from the columns before it, as in `cholesky`."""
    from jax import lax

    n = a.shape[-1]
    rows = jnp.arange(n)

    def column(j, carry):
        L, ok = carry
        lj = L[..., j, :]  # row j: its entries left of the diagonal, zeros from the diagonal on
        s = a[..., j, j] - jnp.sum(lj * lj, axis=-1)
        ok = ok & (s > 0)
        d = jnp.sqrt(jnp.maximum(s, 0))
        below = (a[..., :, j] - jnp.einsum("...ik,...k->...i", L, lj)) / d[..., None]
        col = jnp.where(rows > j, below, jnp.where(rows == j, d[..., None], 0))
        return L.at[..., :, j].set(col), ok

    L, ok = lax.fori_loop(0, n, column, (jnp.zeros_like(a), jnp.ones(a.shape[:-2], bool)))
    return jnp.where(ok[..., None, None], L, jnp.nan)


def triangular_solve_loop(a: jnp.ndarray, b: jnp.ndarray, *, left_side: bool, lower: bool,
                          transpose_a: bool, conjugate_a: bool, unit_diagonal: bool) -> jnp.ndarray:
    """`triangular_solve` as a loop over the rows of the solution (``lax.fori_loop``)."""
    from jax import lax

    del conjugate_a  # real
    if not left_side:  # X op(a) = b  <=>  op(a)^T X^T = b^T
        x = triangular_solve_loop(a, jnp.swapaxes(b, -1, -2), left_side=True, lower=lower,
                                  transpose_a=not transpose_a, conjugate_a=False,
                                  unit_diagonal=unit_diagonal)
        return jnp.swapaxes(x, -1, -2)
    n = a.shape[-1]
    tri = jnp.tril(a) if lower else jnp.triu(a)  # only the named triangle is read
    op = jnp.swapaxes(tri, -1, -2) if transpose_a else tri
    off = jnp.where(jnp.eye(n, dtype=bool), 0, op)
    diag = jnp.diagonal(op, axis1=-2, axis2=-1)
    forward = lower != transpose_a  # op(a) is lower triangular

    def row(k, x):
        i = k if forward else n - 1 - k
        r = b[..., i, :] - jnp.einsum("...j,...jc->...c", off[..., i, :], x)  # rows not yet solved are 0
        return x.at[..., i, :].set(r if unit_diagonal else r / diag[..., i][..., None])

    return lax.fori_loop(0, n, row, jnp.zeros(b.shape, jnp.result_type(a, b)))


def _rule(impl, loop_impl, fallback, operand_index: int, platform: str):
    from jax.interpreters import mlir

    lowered = mlir.lower_fun(impl, multiple_results=False)
    lowered_loop = mlir.lower_fun(loop_impl, multiple_results=False)

    def rule(ctx, *args, **params):
        aval = ctx.avals_in[operand_index]
        if jnp.issubdtype(aval.dtype, jnp.floating):
            if aval.shape[-1] <= MAX_SIZE:
                return lowered(ctx, *args, **params)
            if platform == "cpu":  # no LAPACK call on the CPU (see the module docstring)
                return lowered_loop(ctx, *args, **params)
        return fallback(ctx, *args, **params)

    return rule


def install(platform: str = "cuda") -> bool:
    """Register the small-matrix lowerings for ``platform`` (idempotent). Returns whether they
    are in place; ``False`` where this JAX keeps its rules elsewhere (nothing is changed then)."""
    from jax._src.interpreters import mlir as mlir_internal
    from jax._src.lax import linalg
    from jax.interpreters import mlir

    try:
        table = mlir_internal._platform_specific_lowerings[platform]
        common = mlir_internal._lowerings
    except AttributeError:  # a JAX that keeps its lowering rules elsewhere
        return False
    for prim, impl, loop_impl, index in (
            (linalg.cholesky_p, lambda x: cholesky(x), lambda x: cholesky_loop(x), 0),
            (linalg.triangular_solve_p, triangular_solve, triangular_solve_loop, 0)):
        if (platform, prim) in _installed:
            continue
        entry = table.get(prim) or common.get(prim)
        if entry is None:
            return False
        _installed[(platform, prim)] = entry
        try:
            mlir.register_lowering(prim, _rule(impl, loop_impl, entry.rule, index, platform),
                                   platform=platform)
        except NotImplementedError:  # platform unknown to this jaxlib
            del _installed[(platform, prim)]
            return False
    return True


def install_from_env() -> bool:
    """`install` for ``cpu`` unless ``STMAX_SMALL_LINALG=0``, and for ``cuda`` as well if
    ``STMAX_SMALL_LINALG=1``. Returns whether every requested platform has them."""
    flag = os.environ.get("STMAX_SMALL_LINALG", "")
    ok = install("cpu") if flag != "0" else True
    if flag == "1":
        ok = install("cuda") and ok
    return ok


def installed(platform: str = "cuda") -> bool:
    """Whether `install` has replaced the lowerings on ``platform``."""
    return any(p == platform for p, _ in _installed)


def uninstall(platform: str = "cuda") -> None:
    """Put back the lowerings `install` replaced on ``platform`` (for tests)."""
    from jax._src.interpreters import mlir as mlir_internal

    for (p, prim), entry in list(_installed.items()):
        if p == platform:
            mlir_internal._platform_specific_lowerings[p][prim] = entry
            del _installed[(p, prim)]
