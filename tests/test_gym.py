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
# check_env on cartpole, fish and swimmer; humanoid and manipulator (25-40 s each to compile here)
# and every other task are checked by benchmarks/gym_check_env.py (its results: docs/tasks.md).
CHECK_ENV_TASKS = (NAME, "fish-swim", "swimmer-swimmer6")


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


@pytest.mark.parametrize("name", CHECK_ENV_TASKS)
def test_check_env(name):
    render = _gl_error() is None
    # Made through gymnasium so that it has a spec (the checker then also tries other render modes).
    env = gymnasium.make(tgym.env_id(name), render_mode="rgb_array" if render else None).unwrapped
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
    made = gymnasium.make_vec(
        tgym.env_id(NAME), num_envs=NUM_ENVS, vectorization_mode="vector_entry_point",
        autoreset_mode=AutoresetMode.NEXT_STEP,
    )
    assert made.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP
    assert venv.metadata["autoreset_mode"] == AutoresetMode.SAME_STEP  # per instance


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
    assert reward.shape == (NUM_ENVS,) and reward.dtype == np.float64
    assert terminated.dtype == np.bool_ and truncated.dtype == np.bool_
    np.testing.assert_array_equal(reward, np.asarray(ref.reward))
    np.testing.assert_array_equal(obs, np.asarray(ref.obs))
    assert not terminated.any() and not truncated.any()
    assert "final_obs" not in info
    assert info["nonfinite"].shape == (NUM_ENVS,) and not info["nonfinite"].any()
    assert info["_nonfinite"].all()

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
    assert info["final_obs"].shape == (NUM_ENVS,) and info["final_obs"].dtype == object
    assert all((row is None) != end for row, end in zip(info["final_obs"], ending, strict=True))
    final = np.stack(info["final_obs"][ending])
    assert final.dtype == np.float32
    np.testing.assert_array_equal(final, np.asarray(ref.obs)[ending])
    # Ongoing envs return the reached obs; ended ones the first obs of a pool episode.
    np.testing.assert_array_equal(obs[~ending], np.asarray(ref.obs)[~ending])
    pool_obs = np.asarray(venv.state.pool.obs)
    for row in obs[ending]:
        assert (pool_obs == row).all(axis=1).any()
    new_steps = np.asarray(venv.state.env.step)
    np.testing.assert_array_equal(new_steps[ending], 0)
    np.testing.assert_array_equal(new_steps[~ending], np.asarray(before.step)[~ending] + 1)


# -- gymnasium's conventions, side by side with its SyncVectorEnv over TaskEnv -----------------------

BLOWUP_QVEL = 1e20  # float32 physics overflows within one step from this velocity


class _RestartsFrom(tgym.TaskEnv):
    """`TaskEnv` whose unseeded resets (`SyncVectorEnv`'s autoresets) start from ``start`` when it
    is set: the counterpart of a `TaskVectorEnv` whose reset pool holds copies of ``start``."""

    start = None

    def reset(self, *, seed=None, options=None):
        obs, info = super().reset(seed=seed, options=options)
        if seed is None and self.start is not None:
            self.state = self.start
            obs = np.asarray(self.start.obs, np.float32)
        return obs, info


@functools.cache
def _scenario_fn():
    """(batch state) -> (batch state, its envs one by one, restart state): env 6's physics blows up
    in the first step, envs 0-3 truncate in 1, 2, 3, 5 steps, and every restarted episode (the
    restart state, env 7's initial state moved near the time limit) truncates after 3 steps."""
    task = tasks.load(NAME)
    last = task.episode_length

    def fn(bstate):
        env = bstate.env
        left = jnp.asarray([1, 2, 3, 5, last, last, last, last], env.step.dtype)
        env = env.replace(step=last - left)
        env = env.replace(data=env.data.replace(qvel=env.data.qvel.at[6].set(BLOWUP_QVEL)))
        start = jax.tree.map(lambda x: x[7], bstate.env).replace(step=jnp.asarray(last - 3, jnp.int32))
        pool = jax.tree.map(lambda x: jnp.broadcast_to(x, bstate.pool.step.shape + x.shape), start)
        singles = [jax.tree.map(lambda x, i=i: x[i], env) for i in range(NUM_ENVS)]
        return bstate.replace(env=env, pool=pool), singles, start

    return jax.jit(fn)


def _assert_same(ours, theirs, where="info"):
    """Equal nested infos: keys, masks, dtypes; values to float32 rounding (vmapped vs single physics)."""
    if isinstance(theirs, dict):
        assert sorted(ours) == sorted(theirs), where
        for k in theirs:
            if k != "t":  # RecordEpisodeStatistics' wall-clock times
                _assert_same(ours[k], theirs[k], f"{where}[{k!r}]")
        return
    assert isinstance(ours, np.ndarray) and ours.dtype == theirs.dtype, where
    assert ours.shape == theirs.shape, where
    if theirs.dtype == object:
        assert [x is None for x in ours] == [x is None for x in theirs], where
        for x, y in zip(ours, theirs, strict=True):
            if y is not None:
                assert x.dtype == y.dtype, where
                np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-6, err_msg=where)
    elif theirs.dtype.kind == "f":
        np.testing.assert_allclose(ours, theirs, rtol=1e-5, atol=1e-6, err_msg=where)
    else:
        np.testing.assert_array_equal(ours, theirs, err_msg=where)


@pytest.mark.parametrize("mode", [AutoresetMode.SAME_STEP, AutoresetMode.NEXT_STEP])
def test_vector_matches_sync_vector_env(mode):
    """TaskVectorEnv against gymnasium's SyncVectorEnv over TaskEnv, both under gymnasium's
    RecordEpisodeStatistics: every step's observation, reward, flags and info (final_obs /
    final_info and their masks), through truncations, non-finite physics, the steps after them,
    and a partial reset; the episode statistics equal returns and lengths summed in a loop."""
    from gymnasium.wrappers.vector import RecordEpisodeStatistics

    ours = tgym.TaskVectorEnv(NAME, NUM_ENVS, autoreset_mode=mode.value)
    sync = gymnasium.vector.SyncVectorEnv(
        [functools.partial(_RestartsFrom, NAME)] * NUM_ENVS, autoreset_mode=mode
    )
    assert ours.metadata["autoreset_mode"] is sync.metadata["autoreset_mode"] is mode
    w_ours, w_sync = RecordEpisodeStatistics(ours), RecordEpisodeStatistics(sync)

    o_ours, i_ours = w_ours.reset(seed=0)
    o_sync, i_sync = w_sync.reset(seed=0)
    _assert_same(i_ours, i_sync)
    bstate, singles, start = _scenario_fn()(ours.state)
    ours.state = bstate
    for env, single in zip(sync.envs, singles, strict=True):
        env.state, env.start = single, start
    o_sync = np.stack([np.asarray(s.obs) for s in singles])

    rng = np.random.default_rng(0)
    returns, lengths = np.zeros(NUM_ENVS), np.zeros(NUM_ENVS, int)
    prev_done = np.zeros(NUM_ENVS, bool)
    episodes, saw = 0, set()
    for _ in range(7):
        actions = rng.uniform(-1, 1, ours.action_space.shape).astype(np.float32)
        o_ours, r_ours, te_ours, tr_ours, i_ours = w_ours.step(actions)
        o_sync, r_sync, te_sync, tr_sync, i_sync = w_sync.step(actions)
        assert o_ours.dtype == o_sync.dtype and o_ours.flags.writeable
        np.testing.assert_allclose(o_ours, o_sync, rtol=1e-5, atol=1e-6)
        assert r_ours.dtype == r_sync.dtype
        np.testing.assert_allclose(r_ours, r_sync, rtol=1e-5, atol=1e-6)
        np.testing.assert_array_equal(te_ours, te_sync)
        np.testing.assert_array_equal(tr_ours, tr_sync)
        _assert_same(i_ours, i_sync)
        # Episode statistics from a Python loop over the reference's rewards.
        counts = ~prev_done if mode == AutoresetMode.NEXT_STEP else np.ones(NUM_ENVS, bool)
        returns[counts] += r_sync[counts]
        lengths[counts] += 1
        done = te_sync | tr_sync
        if done.any():
            np.testing.assert_array_equal(i_ours["_episode"], done)
            np.testing.assert_allclose(i_ours["episode"]["r"][done], returns[done], rtol=1e-5, atol=1e-6)
            np.testing.assert_array_equal(i_ours["episode"]["l"][done], lengths[done])
            episodes += done.sum()
        returns[done], lengths[done] = 0.0, 0
        prev_done = done
        saw.update(f"trunc{i}" for i in np.flatnonzero(tr_sync))
        nonfinite = i_sync["final_info"]["nonfinite"] if "final_info" in i_sync else i_sync["nonfinite"]
        saw.update(f"nonfinite{i}" for i in np.flatnonzero(nonfinite))
    # The scenario happened: truncations, the blow-up, restarts ending again.
    assert {"trunc0", "trunc1", "trunc2", "trunc3", "nonfinite6", "trunc6"} <= saw
    # Episode ends (by hand): same-step 3+2+2+1+3 (envs 0, 1, 2, 3, 6), next-step 2+2+2+1+2.
    assert w_ours.episode_count == episodes == (11 if mode == AutoresetMode.SAME_STEP else 9)

    # Partial reset: the envs that just ended (a pending restart at next-step) and env 4.
    mask = prev_done.copy()
    assert mask.any()
    mask[4] = True
    o_ours, i_ours = w_ours.reset(options={"reset_mask": mask})
    o_sync, i_sync = sync.reset(options={"reset_mask": mask.copy()})
    _assert_same(i_ours, i_sync)
    np.testing.assert_array_equal(o_ours[~mask], o_sync[~mask])
    fresh = ours.state.env
    np.testing.assert_array_equal(np.asarray(fresh.step)[mask], 0)
    np.testing.assert_array_equal(o_ours[mask], np.asarray(fresh.obs)[mask])
    # The next step steps every env (a partial reset cancels a pending next-step restart).
    actions = rng.uniform(-1, 1, ours.action_space.shape).astype(np.float32)
    o_ours2, r_ours, te_ours, tr_ours, i_ours = ours.step(actions)
    o_sync2, r_sync, te_sync, tr_sync, i_sync = sync.step(actions)
    np.testing.assert_allclose(o_ours2[~mask], o_sync2[~mask], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(r_ours[~mask], r_sync[~mask], rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(te_ours | tr_ours, te_sync | tr_sync)
    _assert_same(i_ours, i_sync)
    assert not (o_ours2[mask] == o_ours[mask]).all(axis=1).any()
    np.testing.assert_array_equal(np.asarray(ours.state.env.step)[mask], 1)


def test_single_env_nonfinite():
    """A blow-up through TaskEnv: terminated (not truncated), reward 0, zero observation,
    info["nonfinite"], exactly when the physics state is non-finite; steps without a reset keep
    reporting it, and reset() starts a finite episode."""
    task = tasks.load(NAME)
    env = tgym.TaskEnv(NAME)
    env.reset(seed=0)
    data = env.state.data
    env.state = env.state.replace(data=data.replace(qvel=jnp.full_like(data.qvel, BLOWUP_QVEL)))
    action = np.zeros(task.action_size, np.float32)
    for _ in range(2):
        obs, reward, terminated, truncated, info = env.step(action)
        physics = np.concatenate([np.asarray(env.state.data.qpos), np.asarray(env.state.data.qvel)])
        assert not np.isfinite(physics).all()
        assert (terminated, truncated, reward, info) == (True, False, 0.0, {"nonfinite": True})
        np.testing.assert_array_equal(obs, np.zeros(5, np.float32))
    obs, info = env.reset()
    assert np.isfinite(obs).all() and info == {"nonfinite": False}
    obs, reward, terminated, truncated, info = env.step(action)
    assert np.isfinite(obs).all() and not terminated and info == {"nonfinite": False}


def test_vector_env_bad_arguments(venv):
    with pytest.raises(ValueError, match="autoreset_mode must be one of"):
        tgym.TaskVectorEnv(NAME, NUM_ENVS, autoreset_mode=AutoresetMode.DISABLED)
    with pytest.raises(ValueError, match="autoreset_mode must be one of"):
        tgym.TaskVectorEnv(NAME, NUM_ENVS, autoreset_mode="sometimes")
    venv.reset(seed=1)
    before = venv.state
    with pytest.raises(ValueError, match="reset_mask"):
        venv.reset(options={"reset_mask": np.zeros(NUM_ENVS, bool)})
    with pytest.raises(TypeError, match="reset_mask"):
        venv.reset(options={"reset_mask": np.ones(NUM_ENVS, int)})
    with pytest.raises(ValueError, match="reset_mask"):
        venv.reset(options={"reset_mask": np.ones(NUM_ENVS + 1, bool)})
    assert venv.state is before
