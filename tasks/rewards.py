"""JAX port of ``dm_control.utils.rewards.tolerance``, the soft indicator of every suite reward.

The maths is the same as dm-control's: 1 inside ``bounds``, a sigmoid of the distance to the nearest
bound (in units of ``margin``) outside, reaching ``value_at_margin`` at distance ``margin``.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

_DEFAULT_VALUE_AT_MARGIN = 0.1
_SIGMOIDS = (
    "gaussian",
    "hyperbolic",
    "long_tail",
    "reciprocal",
    "cosine",
    "linear",
    "quadratic",
    "tanh_squared",
)


def _sigmoids(x: jax.Array, value_at_1: float, sigmoid: str) -> jax.Array:
    """Returns 1 at ``x == 0``, ``value_at_1`` at ``|x| == 1``, between 0 and 1 elsewhere."""
    if sigmoid in ("cosine", "linear", "quadratic"):
        if not 0 <= value_at_1 < 1:
            raise ValueError(f"`value_at_1` must be in [0, 1), got {value_at_1}.")
    elif not 0 < value_at_1 < 1:
        raise ValueError(f"`value_at_1` must be strictly between 0 and 1, got {value_at_1}.")

    if sigmoid == "gaussian":
        scale = math.sqrt(-2 * math.log(value_at_1))
        return jnp.exp(-0.5 * (x * scale) ** 2)
    if sigmoid == "hyperbolic":
        scale = math.acosh(1 / value_at_1)
        return 1 / jnp.cosh(x * scale)
    if sigmoid == "long_tail":
        scale = math.sqrt(1 / value_at_1 - 1)
        return 1 / ((x * scale) ** 2 + 1)
    if sigmoid == "reciprocal":
        scale = 1 / value_at_1 - 1
        return 1 / (jnp.abs(x) * scale + 1)
    if sigmoid == "cosine":
        scale = math.acos(2 * value_at_1 - 1) / math.pi
        scaled_x = x * scale
        return jnp.where(jnp.abs(scaled_x) < 1, (1 + jnp.cos(jnp.pi * scaled_x)) / 2, 0.0)
    if sigmoid == "linear":
        scaled_x = x * (1 - value_at_1)
        return jnp.where(jnp.abs(scaled_x) < 1, 1 - scaled_x, 0.0)
    if sigmoid == "quadratic":
        scaled_x = x * math.sqrt(1 - value_at_1)
        return jnp.where(jnp.abs(scaled_x) < 1, 1 - scaled_x**2, 0.0)
    if sigmoid == "tanh_squared":
        scale = math.atanh(math.sqrt(1 - value_at_1))
        return 1 - jnp.tanh(x * scale) ** 2
    raise ValueError(f"Unknown sigmoid type {sigmoid!r}; expected one of {_SIGMOIDS}.")


def tolerance(
    x: jax.Array,
    bounds: tuple[float, float] = (0.0, 0.0),
    margin: float = 0.0,
    sigmoid: str = "gaussian",
    value_at_margin: float = _DEFAULT_VALUE_AT_MARGIN,
) -> jax.Array:
    """1 where ``bounds[0] <= x <= bounds[1]``, a ``sigmoid`` of ``distance / margin`` elsewhere.

    Args:
      x: array of any shape.
      bounds: inclusive (lower, upper); may be infinite.
      margin: ``0`` makes the output a hard indicator; ``> 0`` sets how fast it decays outside.
      sigmoid: one of gaussian, hyperbolic, long_tail, reciprocal, cosine, linear, quadratic,
        tanh_squared.
      value_at_margin: output at distance ``margin`` from the nearest bound.

    Returns:
      Array of ``x``'s shape with values in [0, 1].
    """
    lower, upper = bounds
    if lower > upper:
        raise ValueError("Lower bound must be <= upper bound.")
    if margin < 0:
        raise ValueError("`margin` must be non-negative.")
    x = jnp.asarray(x)
    in_bounds = jnp.logical_and(lower <= x, x <= upper)
    if margin == 0:
        return jnp.where(in_bounds, 1.0, 0.0)
    d = jnp.where(x < lower, lower - x, x - upper) / margin
    return jnp.where(in_bounds, 1.0, _sigmoids(d, value_at_margin, sigmoid))
