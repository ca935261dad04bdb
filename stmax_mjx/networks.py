"""Flax networks: the Gaussian proposal (actor) and the critic.

The actor outputs the mean and standard deviation of a Gaussian over pre-squash actions ``u``; the
executed action is ``a = lo + (tanh(u) + 1) / 2 * (hi - lo)``, inside the task's action box. Its
log-probability is exact for what is executed (change of variables through the squash):

    log pi(a|s) = log N(u; mu, sigma) - sum_i log((hi_i - lo_i) / 2 * (1 - tanh(u_i)^2))
"""

from __future__ import annotations

from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

_ACTIVATIONS = {"swish": nn.swish, "tanh": nn.tanh, "relu": nn.relu, "elu": nn.elu}


class MLP(nn.Module):
    hidden: Sequence[int]
    out: int
    activation: str = "swish"
    out_scale: float = 1.0

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        act = _ACTIVATIONS[self.activation]
        for h in self.hidden:
            x = act(nn.Dense(h, kernel_init=nn.initializers.lecun_uniform())(x))
        return nn.Dense(self.out, kernel_init=nn.initializers.variance_scaling(
            self.out_scale, "fan_in", "uniform"))(x)


def std_offset(init_log_std: float, min_std: float) -> float:
    """``softplus^{-1}(exp(init_log_std) - min_std)``, added to the actor's raw std output: the
    initial std is ``exp(init_log_std)``."""
    return float(np.log(np.expm1(max(np.exp(init_log_std) - min_std, 1e-6))))


class Actor(nn.Module):
    """obs (..., D) -> (mean, std) of the pre-squash Gaussian, each (..., A)."""

    hidden: Sequence[int]
    action_size: int
    activation: str = "swish"
    init_log_std: float = 0.0
    min_std: float = 1e-3
    state_dependent_std: bool = True

    @nn.compact
    def __call__(self, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        offset = std_offset(self.init_log_std, self.min_std)
        if self.state_dependent_std:
            out = MLP(self.hidden, 2 * self.action_size, self.activation, out_scale=0.01)(obs)
            mean, raw = jnp.split(out, 2, axis=-1)
        else:
            mean = MLP(self.hidden, self.action_size, self.activation, out_scale=0.01)(obs)
            raw = jnp.broadcast_to(
                self.param("std_param", nn.initializers.zeros, (self.action_size,)), mean.shape)
        return mean, jax.nn.softplus(raw + offset) + self.min_std


class Critic(nn.Module):
    """obs (..., D) -> value (...)."""

    hidden: Sequence[int]
    activation: str = "swish"

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        return MLP(self.hidden, 1, self.activation)(obs)[..., 0]


def squash(u: jax.Array, low: jax.Array, high: jax.Array) -> jax.Array:
    """Pre-squash ``u`` -> action in the box ``[low, high]``."""
    return low + (jnp.tanh(u) + 1) * 0.5 * (high - low)


def log_prob(u: jax.Array, mean: jax.Array, std: jax.Array, low: jax.Array,
             high: jax.Array) -> jax.Array:
    """Exact log-density of the executed action ``squash(u)`` (sums the last axis)."""
    gauss = -0.5 * ((u - mean) / std) ** 2 - jnp.log(std) - 0.5 * np.log(2 * np.pi)
    # log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u)), stable for large |u|.
    log_dtanh = 2.0 * (np.log(2.0) - u - jax.nn.softplus(-2.0 * u))
    log_det = log_dtanh + jnp.log(0.5 * (high - low))
    return jnp.sum(gauss - log_det, axis=-1)


def gaussian_entropy(std: jax.Array) -> jax.Array:
    """Entropy of the pre-squash Gaussian (the entropy bonus; sums the last axis)."""
    return jnp.sum(0.5 + 0.5 * np.log(2 * np.pi) + jnp.log(std), axis=-1)
