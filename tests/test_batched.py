"""The batched env: auto-reset at episode ends and non-finite physics flagged, reset and counted."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

import tasks
from tasks.batched import BatchedEnv


def test_nonfinite_env_is_flagged_reset_and_counted_and_others_unaffected():
    task = tasks.load("cartpole-swingup")
    env = BatchedEnv(task, num_envs=4, pool_size=8)
    state = jax.jit(env.reset)(jax.random.key(0))
    # Env 1 blows up; env 2 is at the last step of its episode.
    data = state.env.data.replace(qvel=state.env.data.qvel.at[1].set(jnp.nan))
    step = state.env.step.at[2].set(task.episode_length - 1)
    state = state.replace(env=state.env.replace(data=data, step=step))
    action = jnp.full((4, 1), 0.3)
    nxt, info = jax.jit(env.step)(state, action)
    assert info.nonfinite.tolist() == [False, True, False, False]
    assert int(info.nonfinite_count) == 1
    assert info.terminated.tolist() == [False, True, False, False]
    assert info.truncated.tolist() == [False, False, True, False]
    assert float(info.reward[1]) == 0.0 and np.all(np.isfinite(np.asarray(info.obs)))
    # Ended envs (1: non-finite, 2: time limit) restart from the reset pool at step 0, finite.
    assert nxt.env.step.tolist() == [1, 0, 0, 1]
    assert np.all(np.isfinite(np.asarray(nxt.env.data.qvel)))
    pool_obs = np.asarray(state.pool.obs)
    for e in (1, 2):
        assert np.any(np.all(np.isclose(pool_obs, np.asarray(nxt.env.obs[e])), axis=1))
    # The others are exactly the task's own step; env 2's final observation is reported in info.
    single = jax.jit(task.step)
    for e in (0, 2, 3):
        one = single(jax.tree.map(lambda x, e=e: x[e], state.env), action[e])
        np.testing.assert_array_equal(np.asarray(info.obs[e]), np.asarray(one.obs))
        if e != 2:
            np.testing.assert_array_equal(np.asarray(nxt.env.obs[e]), np.asarray(one.obs))


def test_stagger_spreads_step_counters():
    task = tasks.load("cartpole-swingup")
    env = BatchedEnv(task, num_envs=64, pool_size=8)
    steps = np.asarray(jax.jit(lambda k: env.reset(k, stagger=True))(jax.random.key(1)).env.step)
    assert steps.min() >= 0 and steps.max() < task.episode_length and len(set(steps.tolist())) > 32
    assert np.all(np.asarray(jax.jit(env.reset)(jax.random.key(1)).env.step) == 0)
