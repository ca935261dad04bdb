"""Running mean / variance of observations (the project's one normaliser)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

# ``normalize``'s clip and variance floor (`stmax_mjx.exported` files carry them).
CLIP, EPS = 10.0, 1e-8


@struct.dataclass
class RunningStats:
    """Mean and variance of everything seen so far (Chan et al.'s parallel merge).

    Attributes:
      count: () number of samples seen (float, starts at a tiny epsilon).
      mean: (D,) running mean.
      var: (D,) running (population) variance.
    """

    count: jax.Array
    mean: jax.Array
    var: jax.Array

    @classmethod
    def create(cls, size: int) -> RunningStats:
        return cls(jnp.asarray(1e-4, jnp.float32), jnp.zeros(size, jnp.float32),
                   jnp.ones(size, jnp.float32))

    def update(self, x: jax.Array) -> RunningStats:
        """Merge a batch ``x`` of shape (..., D)."""
        x = x.reshape(-1, x.shape[-1])
        n = jnp.asarray(x.shape[0], jnp.float32)
        mean_b = x.mean(0)
        var_b = x.var(0)
        total = self.count + n
        delta = mean_b - self.mean
        mean = self.mean + delta * n / total
        m2 = self.var * self.count + var_b * n + delta**2 * self.count * n / total
        return RunningStats(total, mean, m2 / total)

    def normalize(self, x: jax.Array, clip: float = CLIP) -> jax.Array:
        """``clip((x - mean) / sqrt(var + EPS), -clip, clip)``."""
        return jnp.clip((x - self.mean) / jnp.sqrt(self.var + EPS), -clip, clip)
