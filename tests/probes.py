"""Probe tasks whose right answers are known by hand, with the `Task` interface the learner uses.

They carry no physics (``State.data`` is a dummy array), so the learner can be tested in seconds.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from tasks.base import State


class _Probe:
    obs_size = 2
    action_size = 1
    action_low = np.array([-1.0], np.float32)
    action_high = np.array([1.0], np.float32)
    name = "probe"
    n_substeps = 1

    def _state(self, obs, reward, step, terminated, truncated):
        return State(data=jnp.zeros(()), obs=obs, reward=jnp.asarray(reward, jnp.float32),
                     terminated=jnp.asarray(terminated), truncated=jnp.asarray(truncated),
                     step=jnp.asarray(step, jnp.int32), aux={}, nonfinite=jnp.zeros((), bool))

    def reset(self, key: jax.Array) -> State:
        obs = jax.random.normal(key, (self.obs_size,))
        return self._state(obs, 0.0, 0, False, False)


class ConstantReward(_Probe):
    """Reward 1 every step, episodes truncated after ``episode_length`` steps, random observations.

    With bootstrapping on truncation the value of every state is ``r / (1 - gamma)``.
    """

    episode_length = 20

    def step(self, state: State, action: jax.Array) -> State:
        step = state.step + 1
        obs = jax.random.normal(jax.random.key(step), (self.obs_size,)) + state.obs * 0.5
        return self._state(obs, 1.0, step, False, step >= self.episode_length)


class Bandit(_Probe):
    """One-step continuous bandit: reward ``1 - (a - 0.4)^2``, then the episode terminates.

    The best action is 0.4; the policy mean should converge there.
    """

    episode_length = 1
    best = 0.4

    def step(self, state: State, action: jax.Array) -> State:
        reward = 1.0 - (action[0] - self.best) ** 2
        return self._state(state.obs, reward, state.step + 1, True, False)
