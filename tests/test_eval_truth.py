"""`PPO.evaluate` (the train-time evaluation behind every learning curve) against a Python loop.

The loop steps the same episodes one decision at a time through the policy's public ``act``
(`stmax_mjx.policies`; the proposal's mean for the tree's ``proposal`` mode) and the task's
``step``, from the same reset states and with the same per-step keys, and sums the rewards of each
episode up to its end:

    k_reset, k_act = split(key)
    starts = vmap(reset)(split(k_reset, N)), once per train-time evaluation mode
    decision t, key k_t = split(k_act, episode_length)[t]: the act function on all M N states with
    k_t, in the first mode for the first N, the second for the next N, ...

(the arrangement `PPO.evaluate` documents: every mode side by side, one scan). The task is a probe
without physics whose reward depends on every action and whose episodes end at different steps,
so that the returns tell wrong actions, a wrong mode or rewards counted after an episode's end
apart, and the functions compile in seconds.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from stmax_mjx import config
from stmax_mjx.normalize import RunningStats
from stmax_mjx.ppo import PPO
from tasks.base import State

N = 6        # eval.num_envs: episodes per mode and seed
SEEDS = 2    # vmapped like the training loop's evaluation


class Drift:
    """Probe: a linear system driven by the action; reward ``1 - (a - tanh(y) / 2)^2 - x^2 / 10``,
    terminated when ``|x|`` exceeds 1, truncated after ``episode_length`` steps."""

    obs_size = 2
    action_size = 1
    action_low = np.array([-1.0], np.float32)
    action_high = np.array([1.0], np.float32)
    name = "drift"
    episode_length = 16
    n_substeps = 1

    def _state(self, obs, reward, step, terminated, truncated) -> State:
        return State(data=jnp.zeros(()), obs=obs, reward=jnp.asarray(reward, jnp.float32),
                     terminated=jnp.asarray(terminated), truncated=jnp.asarray(truncated),
                     step=jnp.asarray(step, jnp.int32), aux={}, nonfinite=jnp.zeros((), bool))

    def reset(self, key: jax.Array) -> State:
        return self._state(jax.random.normal(key, (2,)), 0.0, 0, False, False)

    def step(self, state: State, action: jax.Array) -> State:
        a = action[0]
        x, y = state.obs[0], state.obs[1]
        obs = jnp.stack([0.8 * x + 0.6 * a + 0.2 * y, 0.9 * y - 0.4 * a])
        reward = 1.0 - (a - 0.5 * jnp.tanh(y)) ** 2 - 0.1 * x**2
        step = state.step + 1
        terminated = jnp.abs(obs[0]) > 1.0
        return self._state(obs, reward, step, terminated, (step >= self.episode_length) & ~terminated)


TREES = {
    "depth0": {},
    "depth1": {"depth": 1, "branching": [4]},
    "depth2-E-learned": {"depth": 2, "branching": [3, 2], "variant": "E", "leaf": "learned",
                         "leaf_hidden": [8], "beta_init": 2.0},
}


def _ppo(tree: dict) -> PPO:
    cfg = config.from_dict({
        "env": {"num_envs": 4, "reset_pool": 8},
        "network": {"policy_hidden": [8], "value_hidden": [8]},
        "ppo": {"num_steps": 4, "num_epochs": 1, "num_minibatches": 1},
        "eval": {"every": 0, "num_envs": N},
        "tree": tree,
    })
    return PPO(cfg, task=Drift())


def _train_states(ppo: PPO):
    """Initial states of ``SEEDS`` seeds, each with its own observation normaliser far from the
    identity (so that an unnormalised observation anywhere changes the actions)."""
    ts = jax.jit(jax.vmap(ppo.init))(jax.random.split(jax.random.key(3), SEEDS))
    stats = RunningStats(count=jnp.full((SEEDS,), 100.0),
                         mean=jnp.array([[0.4, -0.3], [-0.2, 0.5]]),
                         var=jnp.array([[2.5, 0.4], [0.6, 3.0]]))
    return ts.replace(obs_stats=stats)


def _loop_returns(ppo: PPO, params, stats: RunningStats, key: jax.Array
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Returns and lengths (M N,) of the episodes of each of the policy's train-time evaluation modes
    in turn (``mean``, ``sample`` and, for the tree, ``proposal``: the proposal's mean alone), one
    decision at a time through the policy's public `act`."""
    task, policy = ppo.task, ppo.policy
    modes = policy.train_eval_modes

    def act(mode):
        if mode == "proposal":
            return jax.jit(lambda s, k: policy.sample_proposal(params, stats.normalize(s.obs), k,
                                                               mean=True)[0])
        return jax.jit(lambda s, k: policy.act(params, stats, s.obs, s, k, mode).action)

    acts = [act(m) for m in modes]
    step = jax.jit(jax.vmap(task.step))
    k_reset, k_act = jax.random.split(key)
    starts = jax.vmap(task.reset)(jax.random.split(k_reset, N))
    M = len(modes)
    states = jax.tree.map(lambda x: jnp.concatenate([x] * M), starts)
    returns, lengths = np.zeros(M * N), np.zeros(M * N, int)
    alive = np.ones(M * N, bool)
    for k in jax.random.split(k_act, task.episode_length):
        action = np.concatenate([np.asarray(a(states, k))[i * N:(i + 1) * N] for i, a in enumerate(acts)])
        states = step(states, jnp.asarray(action))
        for i in range(M * N):
            if alive[i]:
                returns[i] += float(states.reward[i])
                lengths[i] += 1
                alive[i] = not (bool(states.terminated[i]) or bool(states.truncated[i]))
    return returns, lengths


@pytest.mark.parametrize("tree", list(TREES))
def test_evaluate_matches_a_python_loop_over_decisions(tree):
    ppo = _ppo(TREES[tree])
    ts = _train_states(ppo)
    keys = jax.random.split(jax.random.key(11), SEEDS)
    out = jax.device_get(jax.jit(jax.vmap(ppo.evaluate))(ts, keys))
    assert sorted(out) == sorted(ppo.policy.train_eval_modes)
    for s in range(SEEDS):
        params = jax.tree.map(lambda x, s=s: x[s], ts.params)
        stats = jax.tree.map(lambda x, s=s: x[s], ts.obs_stats)
        want, lengths = _loop_returns(ppo, params, stats, keys[s])
        # the check can tell the modes and the episode ends apart
        assert np.abs(want[:N] - want[N:2 * N]).max() > 0.1, "mean and sample returns coincide"
        assert lengths.min() < ppo.task.episode_length - 1, "no episode terminated early"
        assert (lengths == ppo.task.episode_length).any(), "no episode reached the time limit"
        np.testing.assert_allclose(out["mean"][s], want[:N], rtol=1e-5, atol=1e-5,
                                   err_msg=f"{tree}: mode mean, seed {s}")
        for i, mode in enumerate(ppo.policy.train_eval_modes):
            np.testing.assert_allclose(out[mode][s], want[i * N:(i + 1) * N], rtol=1e-5, atol=1e-5,
                                       err_msg=f"{tree}: mode {mode}, seed {s}")
