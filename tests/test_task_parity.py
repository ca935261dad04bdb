"""Every task against dm-control itself.

1. Reward and observation: dm-control's own environment runs under random actions; at many visited
   states (after ``physics.forward()``) its ``get_reward``/``get_observation`` are compared with the
   MJX task's ``reward``/``observation`` of the state mirroring it (``state_from_arrays`` of
   ``dm_control_arrays``, as ``state_from_dm_control``). Tolerance: 1e-4 relative (``rtol``) with
   a 1e-5 absolute floor for entries near zero (float32 MJX against float64 dm-control).
2. Divergence: from the same visited states both step ``DIVERGENCE_STEPS`` agent steps with the same
   actions; the divergence of the MJX observation from the one dm-control's ``env.step`` returns
   stays within the task's measured ``divergence_tolerance``.
(Initial states: tests/test_task_initial_states.py.)
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from dm_control.rl.control import flatten_observation

import tasks
from tasks.base import DIVERGENCE_STEPS, State

RTOL, ATOL = 1e-4, 1e-5
N_STEPS = 120        # random-action steps of each dm-control episode
CHECK_EVERY = 4      # compare reward/observation at every 4th visited state
DIVERGE_AT = (20, 60, 100)


def _dm_obs(env) -> tuple[np.ndarray, float]:
    env.physics.forward()
    obs = flatten_observation(env.task.get_observation(env.physics))["observations"]
    return np.asarray(obs, np.float64), float(env.task.get_reward(env.physics))


@functools.cache
def _physics_fn(name: str):
    """``f(dm-control physics arrays, actions) -> (data, data after each action)``: the forwarded
    MJX physics mirroring dm-control's and a rollout of ``Task.step`` from it, physics only (JAX
    drops the observations and rewards that no output needs). The tasks of one domain that share a
    model (walker's three, humanoid's, cartpole's, ...) lower to one program, compiled once through
    the persistent compilation cache; what differs per task is in `_score_fn`."""
    task = tasks.load(name)

    def physics(arrays, step, actions):
        state = task.state_from_arrays(*arrays, task.default_aux(), step)

        def body(s, a):
            s = task.step(s, a)
            return s, s.data
        return state.data, jax.lax.scan(body, state, actions)[1]

    return jax.jit(physics)


@functools.cache
def _score_fn(name: str):
    """``f(data, aux) -> (observation, reward)`` of the task's state at ``data`` (``Task.observation``
    and ``Task.reward``), for one state or, with ``batched``, a leading axis of them."""
    task = tasks.load(name)

    def score(data, aux):
        zero = jnp.zeros(())
        state = State(data=data, obs=zero, reward=zero, terminated=zero, truncated=zero, step=zero,
                      aux=aux, nonfinite=zero)
        return task.observation(state), task.reward(state)

    return jax.jit(score), jax.jit(jax.vmap(score, in_axes=(0, None)))


@pytest.mark.parametrize("name", tasks.names())
def test_reward_observation_and_divergence(name):
    task = tasks.load(name)
    env = task.dm_control_env(seed=1)
    env.reset()
    rng = np.random.default_rng(0)
    lo, hi = task.action_low, task.action_high
    # DIVERGENCE_STEPS extra rows: every check rolls out that many actions (one compiled shape)
    actions = rng.uniform(lo, hi, size=(N_STEPS + 2 * DIVERGENCE_STEPS, task.action_size))
    score, score_batch = _score_fn(name)
    worst_rel = 0.0
    divergence = {}
    pending = {}
    for t in range(N_STEPS + DIVERGENCE_STEPS):
        if t % CHECK_EVERY == 0 or t in DIVERGE_AT:
            obs, rew = _dm_obs(env)
            acts = jnp.asarray(actions[t:t + DIVERGENCE_STEPS], jnp.float32)
            *arrays, aux, step = task.dm_control_arrays(env.physics, step=t)
            data, rollout = _physics_fn(name)(tuple(arrays), step, acts)
            ours, our_rew = (np.asarray(x) for x in score(data, aux))
            np.testing.assert_allclose(ours, obs, rtol=RTOL, atol=ATOL,
                                       err_msg=f"{name}: observation at step {t}")
            np.testing.assert_allclose(float(our_rew), rew, rtol=RTOL, atol=ATOL,
                                       err_msg=f"{name}: reward at step {t}")
            rel = np.abs(ours - obs) / (1 + np.abs(obs))
            worst_rel = max(worst_rel, float(np.max(rel)))
            if t in DIVERGE_AT:
                pending[t] = score_batch(rollout, aux)[0]
        if t - DIVERGENCE_STEPS + 1 in pending:
            start = t - DIVERGENCE_STEPS + 1
            # dm-control's own step observation: acceleration-stage sensors (touch) come from the
            # last substep there, as in Task.step (a physics.forward() would recompute them).
            timestep = env.step(actions[t])
            obs = np.asarray(flatten_observation(timestep.observation)["observations"], np.float64)
            mjx_obs = np.asarray(pending.pop(start))[-1]
            divergence[start] = float(np.max(np.abs(mjx_obs - obs) / (1 + np.abs(obs))))
            continue
        env.step(actions[t])
    assert divergence, "no divergence check ran"
    worst = max(divergence.values())
    print(f"{name}: obs rel err {worst_rel:.2e}, {DIVERGENCE_STEPS}-step divergence {worst:.2e}")
    assert worst <= task.divergence_tolerance, (
        f"{name}: {DIVERGENCE_STEPS}-step divergence {divergence} exceeds {task.divergence_tolerance}")
