"""The gymnasium front-ends (`tasks.gym`): env checker, parity with `Task.step`, autoreset."""

from __future__ import annotations

import os

# Headless rendering: EGL works in this container (OSMesa is the fallback elsewhere). Must be set
# before mujoco creates its first GL context.
os.environ.setdefault("MUJOCO_GL", "egl")

import functools
import warnings

import gymnasium
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from gymnasium.vector import AutoresetMode

import tasks
import tasks.gym as tgym

NAME = "cartpole-swingup"
NUM_ENVS = 8


@functools.cache
def _gl_error() -> str | None:
    """None if an offscreen GL context can be made here, else why not."""
    try:
        m = mujoco.MjModel.from_xml_string("<mujoco><worldbody/></mujoco>")
        r = mujoco.Renderer(m, 8, 8)
        r.close()
    except Exception as e:  # any failure: no usable GL backend
        return f"no GL backend (MUJOCO_GL={os.environ.get('MUJOCO_GL')}): {e}"
    return None


@functools.cache
def _ref_step():
    """The task's own step, jitted independently of tasks.gym's cache."""
    task = tasks.load(NAME)
    return jax.jit(lambda s, a: task.step(s, a))


@functools.cache
def _ref_batch_step():
    task = tasks.load(NAME)
    return jax.jit(jax.vmap(lambda s, a: task.step(s, a)))


def test_registered_and_idempotent():
    ids = tgym.register_all()
    assert ids == [f"stmax/{n}-v0" for n in tasks.names()]
    assert tgym.register_all() == ids
    for gid in ids:
        assert gid in gymnasium.registry
    assert "stmax/cartpole-swingup-v0" in gymnasium.registry


def test_check_env():
    render = _gl_error() is None
    # Made through gymnasium so that it has a spec (the checker then also tries other render modes).
    env = gymnasium.make(tgym.env_id(NAME), render_mode="rgb_array" if render else None).unwrapped
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*infinity.*")  # the obs box is unbounded
        check_env(env, skip_render_check=not render)
    env.close()


def test_make_and_shared_compilation():
    env = gymnasium.make(tgym.env_id(NAME))
    other = tgym.TaskEnv(NAME)
    assert env.unwrapped._step_fn is other._step_fn
    assert env.observation_space == gymnasium.spaces.Box(-np.inf, np.inf, (5,), np.float32)
    task = tasks.load(NAME)
    np.testing.assert_array_equal(env.action_space.low, task.action_low)
    np.testing.assert_array_equal(env.action_space.high, task.action_high)
    assert env.action_space.dtype == np.float32
    assert env.unwrapped.metadata["render_fps"] == 100


def test_reset_deterministic():
    a, b = tgym.TaskEnv(NAME), tgym.TaskEnv(NAME)
    oa, ia = a.reset(seed=7)
    ob, _ = b.reset(seed=7)
    np.testing.assert_array_equal(oa, ob)
    assert oa.dtype == np.float32 and oa.shape == (5,)
    assert ia == {"nonfinite": False}
    oc, _ = b.reset(seed=8)
    assert not np.array_equal(oa, oc)
    od, _ = b.reset()  # unseeded: continues the seeded generator, a new episode
    assert not np.array_equal(oc, od)


def test_step_equals_task_step():
    task = tasks.load(NAME)
    env = tgym.TaskEnv(NAME)
    env.reset(seed=3)
    rng = np.random.default_rng(0)
    ref = env.state
    for _ in range(5):
        action = rng.uniform(task.action_low, task.action_high).astype(np.float32)
        obs, reward, terminated, truncated, info = env.step(action)
        ref = _ref_step()(ref, jnp.asarray(action))
        np.testing.assert_array_equal(obs, np.asarray(ref.obs))
        assert isinstance(reward, float) and reward == float(ref.reward)
        assert terminated is bool(ref.terminated) and truncated is bool(ref.truncated)
        assert info == {"nonfinite": False}


def test_truncation_at_time_limit():
    task = tasks.load(NAME)
    env = tgym.TaskEnv(NAME)
    env.reset(seed=0)
    env.state = env.state.replace(step=jnp.asarray(task.episode_length - 1, jnp.int32))
    _, _, terminated, truncated, _ = env.step(np.zeros(task.action_size, np.float32))
    assert truncated and not terminated


def test_render():
    if _gl_error() is not None:
        pytest.skip(_gl_error())
    env = tgym.TaskEnv(NAME, render_mode="rgb_array", width=64, height=48, camera=0)
    env.reset(seed=0)
    first = env.render()
    assert first.shape == (48, 64, 3) and first.dtype == np.uint8
    assert first.std() > 0
    # The pole hangs down at reset; put it upright and the picture changes.
    qpos = env.state.data.qpos.at[1].set(0.0)
    env.state = env.state.replace(data=env.state.data.replace(qpos=qpos))
    assert not np.array_equal(env.render(), first)
    env.close()


@pytest.fixture(scope="module")
def venv():
    return tgym.TaskVectorEnv(NAME, NUM_ENVS)


def test_vector_spaces_and_make_vec(venv):
    assert venv.metadata["autoreset_mode"] == AutoresetMode.SAME_STEP
    assert venv.observation_space.shape == (NUM_ENVS, 5)
    assert venv.action_space.shape == (NUM_ENVS, 1)
    assert venv.single_observation_space.dtype == np.float32
    made = gymnasium.make_vec(
        tgym.env_id(NAME), num_envs=NUM_ENVS, vectorization_mode="vector_entry_point"
    )
    assert isinstance(made.unwrapped, tgym.TaskVectorEnv)
    assert made.unwrapped._step_fn is venv._step_fn  # compiled once per task and batch shape


def test_vector_step(venv):
    task = tasks.load(NAME)
    obs, info = venv.reset(seed=0)
    assert obs.shape == (NUM_ENVS, 5) and obs.dtype == np.float32
    assert venv.observation_space.contains(obs)
    obs2, _ = venv.reset(seed=0)
    np.testing.assert_array_equal(obs, obs2)

    venv.action_space.seed(0)
    actions = venv.action_space.sample()
    before = venv.state.env
    obs, reward, terminated, truncated, info = venv.step(actions)
    ref = _ref_batch_step()(before, jnp.asarray(actions))
    assert obs.shape == (NUM_ENVS, 5) and obs.dtype == np.float32
    assert reward.shape == (NUM_ENVS,) and reward.dtype == np.float32
    assert terminated.dtype == np.bool_ and truncated.dtype == np.bool_
    np.testing.assert_array_equal(reward, np.asarray(ref.reward))
    np.testing.assert_array_equal(obs, np.asarray(ref.obs))
    assert not terminated.any() and not truncated.any()
    assert "final_obs" not in info
    assert info["nonfinite"].shape == (NUM_ENVS,) and not info["nonfinite"].any()
    assert info["_nonfinite"].all()
    np.testing.assert_array_equal(info["nonfinite_count"], 0)

    # Half of the envs at their last step: those end now and are reset from the pool.
    ending = np.arange(NUM_ENVS) % 2 == 0
    state = venv.state
    steps = jnp.where(jnp.asarray(ending), task.episode_length - 1, state.env.step)
    venv.state = state.replace(env=state.env.replace(step=steps))
    before = venv.state.env
    actions = venv.action_space.sample()
    obs, reward, terminated, truncated, info = venv.step(actions)
    ref = _ref_batch_step()(before, jnp.asarray(actions))
    np.testing.assert_array_equal(truncated, ending)
    assert not terminated.any()
    np.testing.assert_array_equal(reward, np.asarray(ref.reward))
    np.testing.assert_array_equal(info["_final_obs"], ending)
    assert info["final_obs"].shape == (NUM_ENVS, 5) and info["final_obs"].dtype == np.float32
    np.testing.assert_array_equal(info["final_obs"][ending], np.asarray(ref.obs)[ending])
    # Ongoing envs return the reached obs; ended ones the first obs of a pool episode.
    np.testing.assert_array_equal(obs[~ending], np.asarray(ref.obs)[~ending])
    pool_obs = np.asarray(venv.state.pool.obs)
    for row in obs[ending]:
        assert (pool_obs == row).all(axis=1).any()
    new_steps = np.asarray(venv.state.env.step)
    np.testing.assert_array_equal(new_steps[ending], 0)
    np.testing.assert_array_equal(new_steps[~ending], np.asarray(before.step)[~ending] + 1)
