"""Every task's initial states against dm-control's: mean (within 5 standard errors) and
interquartile range of every reset observation entry match dm-control's ``initialize_episode``."""

from __future__ import annotations

import jax
import numpy as np
import pytest
from dm_control.rl.control import flatten_observation

import tasks

N_RESETS = 512
# swimmer's to_target mixes a close (probability 0.2, box 0.3) and a far (box 2) target, seen from
# the rotated head: at 512 resets its interquartile range differs by up to 1.6x between two
# dm-control seeds; at 4096, by at most 1.06x.
N_RESETS_BY_DOMAIN = {"swimmer": 4096}


def _reset_obs(task):
    """The reset observations alone, compiled: JAX drops the rest of the state (a smaller program),
    and the tasks of one domain whose resets agree (humanoid's three, walker's, hopper's, ...) lower
    to one program, compiled once through the persistent cache."""
    return jax.jit(lambda keys: jax.vmap(task.reset)(keys).obs)


@pytest.mark.parametrize("name", tasks.names())
def test_initial_state_distribution(name):
    task = tasks.load(name)
    n_resets = N_RESETS_BY_DOMAIN.get(task.domain, N_RESETS)
    env = task.dm_control_env(seed=2)
    dm = np.stack([flatten_observation(env.reset().observation)["observations"] for _ in range(n_resets)])
    keys = jax.random.split(jax.random.key(3), n_resets)
    ours = np.asarray(_reset_obs(task)(keys), np.float64)
    assert ours.shape == dm.shape
    se = np.sqrt((dm.var(0) + ours.var(0)) / n_resets)
    np.testing.assert_array_less(np.abs(ours.mean(0) - dm.mean(0)), 5 * se + 1e-4,
                                 err_msg=f"{name}: mean of the initial observation")
    # Spread: interquartile ranges (robust to the heavy tails of e.g. contact forces at reset).
    iqr = lambda x: np.subtract(*np.percentile(x, [75, 25], axis=0))  # noqa: E731
    spread = iqr(dm) > 1e-3
    ratio = iqr(ours)[spread] / iqr(dm)[spread]
    assert np.all((ratio > 0.8) & (ratio < 1.25)), f"{name}: interquartile-range ratio {ratio}"
