"""Gymnasium front-ends for the MJX tasks: a `TaskEnv` per task and a `TaskVectorEnv` over a batch.

    import gymnasium, tasks.gym                       # importing registers ``stmax/<task>-v0``
    env = gymnasium.make("stmax/cartpole-swingup-v0", render_mode="rgb_array")
    envs = gymnasium.make_vec("stmax/cartpole-swingup-v0", num_envs=1024,
                              vectorization_mode="vector_entry_point")

Both take and return numpy arrays; the state lives on the JAX device between calls. The jitted
functions are cached per task name (and batch shape), so many environments of one task compile once.

`TaskEnv` renders (``render_mode="rgb_array"``) with `mujoco.Renderer` on its own copy of the
task's C model, after `Task.prepare_render_model` has written the task state (e.g. the target
position) into it. Headless machines need ``MUJOCO_GL=egl`` (or ``osmesa``) set before the first
render.

`TaskVectorEnv` steps `tasks.batched.BatchedEnv` and returns what gymnasium's own
`gymnasium.vector.SyncVectorEnv` over ``num_envs`` `TaskEnv` returns for the same autoreset mode
(``autoreset_mode=``: *same-step*, the default, or *next-step*; ``metadata["autoreset_mode"]``), so
gymnasium's vector wrappers (e.g. ``gymnasium.wrappers.vector.RecordEpisodeStatistics``) work on it.
The one difference: an ended episode restarts from the reset pool (`BatchedEnv`) rather than from a
fresh draw of the initial-state distribution.

Non-finite physics: `Task.step` flags it; the env's step then returns ``terminated=True``, reward 0,
a zero observation and ``info["nonfinite"] = True``, and the vector env restarts that env as after
any other episode end (see `TaskVectorEnv` for where the flag appears in each autoreset mode).
"""

from __future__ import annotations

import copy
import functools
from typing import Any

import gymnasium
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

import tasks
from tasks.base import State, Task
from tasks.batched import BatchedEnv, BatchState

ENV_ID_FORMAT = "stmax/{}-v0"


def _setup() -> None:
    """The library's process set-up (`stmax_mjx.runtime.setup`), at environment construction."""
    from stmax_mjx import runtime

    runtime.setup()


def env_id(name: str) -> str:
    """The gymnasium id of task ``name``: ``stmax/<name>-v0``."""
    return ENV_ID_FORMAT.format(name)


# -- compiled functions, shared by every environment of a task -------------------------------------


@functools.cache
def _single_fns(name: str):
    """(jit(task.reset), jit(task.step)) of task ``name`` (compiled once per process)."""
    task = tasks.load(name)
    return jax.jit(task.reset), jax.jit(task.step)


@functools.cache
def _batched_fns(name: str, num_envs: int, pool_size: int | None):
    """(BatchedEnv, jit(reset), jit(step)) of task ``name`` for one batch shape."""
    batched = BatchedEnv(tasks.load(name), num_envs, pool_size)
    return batched, jax.jit(batched.reset), jax.jit(batched.step)


def _seed_key(rng: np.random.Generator) -> jax.Array:
    return jax.random.key(int(rng.integers(0, 2**31 - 1)))


def _spaces(task: Task) -> tuple[gymnasium.spaces.Box, gymnasium.spaces.Box]:
    obs = gymnasium.spaces.Box(-np.inf, np.inf, (task.obs_size,), np.float32)
    act = gymnasium.spaces.Box(
        task.action_low.astype(np.float32), task.action_high.astype(np.float32), dtype=np.float32
    )
    return obs, act


# -- single environment ----------------------------------------------------------------------------


class _HoldsState:
    """The current MJX state of an env (``State`` or ``BatchState``), settable, e.g. to start from
    chosen states; reading it before ``reset()`` is an error."""

    _state = None

    @property
    def state(self):
        if self._state is None:
            raise RuntimeError("call reset() first")
        return self._state

    @state.setter
    def state(self, value) -> None:
        self._state = value


class TaskEnv(_HoldsState, gymnasium.Env):
    """One environment of a task as a `gymnasium.Env` (numpy in and out).

    Args:
      task_name: a name from `tasks.names()`.
      render_mode: ``None`` or ``"rgb_array"``.
      width, height: rendered image size (dm-control's default 320x240).
      camera: camera name or id for rendering (-1: MuJoCo's free camera, dm-control's default).

    ``step`` returns the task's reward, ``terminated``/``truncated`` from its `State` (the task
    truncates at its own time limit), and ``info["nonfinite"]`` (the physics became non-finite on
    this step; the episode is then terminated, not truncated, with reward 0 and a zero
    observation). The physics state stays non-finite: further steps without ``reset()`` return the
    same; ``reset()`` starts a new episode.
    """

    metadata: dict[str, Any] = {"render_modes": ["rgb_array"], "render_fps": 50}

    def __init__(
        self,
        task_name: str,
        render_mode: str | None = None,
        width: int = 320,
        height: int = 240,
        camera: int | str = -1,
    ):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        _setup()  # before the step is lowered (see stmax_mjx/runtime.py)
        self.task_name = task_name
        self.task = tasks.load(task_name)
        self._reset_fn, self._step_fn = _single_fns(task_name)
        self.observation_space, self.action_space = _spaces(self.task)
        control_dt = float(self.task.mj_model.opt.timestep) * self.task.n_substeps
        self.metadata = {**type(self).metadata, "render_fps": int(round(1.0 / control_dt))}
        self.render_mode = render_mode
        self.width, self.height, self.camera = width, height, camera
        self._state: State | None = None
        self._render_model: mujoco.MjModel | None = None
        self._render_data: mujoco.MjData | None = None
        self._renderer: mujoco.Renderer | None = None

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        self._state = self._reset_fn(_seed_key(self.np_random))
        return np.asarray(self._state.obs, np.float32), {"nonfinite": False}

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        action = np.asarray(action, np.float32).reshape(self.action_space.shape)
        self._state = self._step_fn(self.state, action)
        obs, reward, terminated, truncated, nonfinite = jax.device_get((
            self._state.obs,
            self._state.reward,
            self._state.terminated,
            self._state.truncated,
            self._state.nonfinite,
        ))
        info = {"nonfinite": bool(nonfinite)}
        return np.asarray(obs, np.float32), float(reward), bool(terminated), bool(truncated), info

    def render(self) -> np.ndarray | None:
        if self.render_mode is None:
            gymnasium.logger.warn("render() called without render_mode='rgb_array'")
            return None
        if self._renderer is None:
            self._render_model = copy.deepcopy(self.task.mj_model)
            self._render_data = mujoco.MjData(self._render_model)
            self._renderer = mujoco.Renderer(self._render_model, self.height, self.width)
        m, d = self._render_model, self._render_data
        if self._state is not None:
            s = jax.device_get(self._state)
            self.task.prepare_render_model(m, {k: np.asarray(v) for k, v in s.aux.items()})
            sd = s.data
            d.qpos[:] = sd.qpos
            d.qvel[:] = sd.qvel
            d.ctrl[:] = sd.ctrl
            if m.na:
                d.act[:] = sd.act
            if m.nmocap:
                d.mocap_pos[:] = sd.mocap_pos
                d.mocap_quat[:] = sd.mocap_quat
            d.time = float(sd.time)
        mujoco.mj_forward(m, d)
        self._renderer.update_scene(d, camera=self.camera)
        return self._renderer.render()

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        super().close()


# -- vector environment ----------------------------------------------------------------------------


@jax.jit
def _where_envs(mask: jax.Array, new: State, old: State) -> State:
    """``new`` for the envs where the (E,) ``mask`` is set, ``old`` elsewhere."""

    def pick(a: jax.Array, b: jax.Array) -> jax.Array:
        return jnp.where(mask.reshape(mask.shape + (1,) * (a.ndim - 1)), a, b)

    return jax.tree.map(pick, new, old)


def _reset_mask(options: dict[str, Any] | None, num_envs: int) -> np.ndarray | None:
    """``options["reset_mask"]``, checked as `gymnasium.vector.SyncVectorEnv` checks it, or None."""
    if options is None or "reset_mask" not in options:
        return None
    mask = options["reset_mask"]
    if not isinstance(mask, np.ndarray):
        raise TypeError(f"`options['reset_mask']` must be a numpy array, got {type(mask)}")
    if mask.shape != (num_envs,):
        raise ValueError(f"`options['reset_mask']` must have shape `({num_envs},)`, got {mask.shape}")
    if mask.dtype != np.bool_:
        raise TypeError(f"`options['reset_mask']` must have `dtype=np.bool_`, got {mask.dtype}")
    if not mask.any():
        raise ValueError("`options['reset_mask']` must have at least one True value")
    return mask.copy()


class TaskVectorEnv(_HoldsState, VectorEnv):
    """``num_envs`` environments of a task as one `gymnasium.vector.VectorEnv` over `BatchedEnv`.

    Args:
      task_name: a name from `tasks.names()`.
      num_envs: batch size.
      pool_size: `BatchedEnv`'s reset pool (default ``max(num_envs, 256)``).
      autoreset_mode: `AutoresetMode.SAME_STEP` (default) or `AutoresetMode.NEXT_STEP` (or their
        values ``"SameStep"``, ``"NextStep"``); ``metadata["autoreset_mode"]`` holds it.
        ``DISABLED`` is refused: `BatchedEnv` restarts every ended episode inside its step.

    Every step, reset and info is what `gymnasium.vector.SyncVectorEnv` (same ``autoreset_mode``)
    over ``num_envs`` `TaskEnv` returns, except that an ended episode restarts from the reset pool
    instead of a fresh draw of the task's initial-state distribution:

    - *same-step*: for an env whose episode ended, ``step`` returns the reward, ``terminated`` and
      ``truncated`` of that last step but the first observation of the next episode; the reached
      observation is in ``info["final_obs"]`` (an (E,) object array: an (obs_size,) float32 array
      for each ended env, None for the others), the single env's step info in
      ``info["final_info"]`` (``{"nonfinite": (E,) bool, "_nonfinite": ended}``), each with its mask
      (``info["_final_obs"]``, ``info["_final_info"]``: the ended envs). Both keys are absent when
      no episode ended.
    - *next-step*: the step that ends an episode returns the reached observation; the next ``step``
      of that env ignores its action and returns the first observation of the next episode, reward
      0, ``terminated`` and ``truncated`` False.

    Rewards are float64 ((E,), as `SyncVectorEnv` batches the single env's float), observations
    float32. ``info["nonfinite"]`` ((E,) bool, mask ``info["_nonfinite"]`` all True) is the single
    env's info of that step: for an env that was reset in the step (an ended one at same-step, a
    resetting one at next-step) the reset's False.

    Non-finite physics: the env's step is `TaskEnv`'s (``terminated`` True, reward 0, zero
    observation, ``nonfinite`` True in that step's info), so at same-step it appears as
    ``info["final_info"]["nonfinite"]`` of the ended env, at next-step as ``info["nonfinite"]`` of
    the step that ended it; the env then restarts as after any other episode end.

    ``reset(options={"reset_mask": m})`` resets only the envs where the (E,) bool array ``m`` is
    set (fresh draws of the initial-state distribution; a pending next-step restart of those envs is
    dropped) and returns the others' last observations; ``reset`` takes one int ``seed`` (or None)
    for the whole batch. Setting `state` makes it the current state of every env (no restart
    pending).
    """

    metadata: dict[str, Any] = {"autoreset_mode": AutoresetMode.SAME_STEP, "render_modes": []}

    def __init__(
        self,
        task_name: str,
        num_envs: int,
        pool_size: int | None = None,
        autoreset_mode: AutoresetMode | str = AutoresetMode.SAME_STEP,
        **kwargs: Any,
    ):
        if kwargs.pop("render_mode", None) is not None:
            raise ValueError("TaskVectorEnv does not render; use TaskEnv")
        _setup()  # before the step is lowered (see stmax_mjx/runtime.py)
        if kwargs:
            raise TypeError(f"unexpected arguments {sorted(kwargs)}")
        modes = (AutoresetMode.SAME_STEP, AutoresetMode.NEXT_STEP)
        try:
            mode = AutoresetMode(autoreset_mode)
        except ValueError:
            mode = None
        if mode not in modes:
            raise ValueError(
                f"autoreset_mode must be one of {[m.value for m in modes]}, got {autoreset_mode!r}"
            )
        self.autoreset_mode = mode
        self.task_name = task_name
        self.task = tasks.load(task_name)
        self.num_envs = int(num_envs)
        self.batched, self._reset_fn, self._step_fn = _batched_fns(
            task_name, self.num_envs, pool_size
        )
        self.metadata = {**type(self).metadata, "autoreset_mode": mode}
        self.single_observation_space, self.single_action_space = _spaces(self.task)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.render_mode = None
        self._state: BatchState | None = None
        # The observations last returned, and (next-step) the envs whose next step is a reset.
        self._obs = np.zeros(self.observation_space.shape, np.float32)
        self._autoreset = np.zeros(self.num_envs, np.bool_)

    @_HoldsState.state.setter
    def state(self, value: BatchState) -> None:
        self._state = value
        self._obs = np.array(value.env.obs, np.float32)
        self._autoreset[:] = False

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        mask = _reset_mask(options, self.num_envs)
        old = self.state if mask is not None else None
        super().reset(seed=seed)
        fresh = self._reset_fn(_seed_key(self.np_random))
        if mask is None:
            self._state = fresh
            self._obs = np.array(fresh.env.obs, np.float32)
            self._autoreset[:] = False
            everywhere = np.ones(self.num_envs, np.bool_)
        else:
            self._state = old.replace(env=_where_envs(jnp.asarray(mask), fresh.env, old.env))
            self._obs[mask] = np.asarray(fresh.env.obs, np.float32)[mask]
            self._autoreset[mask] = False
            everywhere = mask
        infos = {"nonfinite": np.zeros(self.num_envs, np.bool_), "_nonfinite": everywhere}
        return self._obs.copy(), infos

    def step(
        self, actions: Any
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        actions = jnp.asarray(np.asarray(actions, np.float32).reshape(self.action_space.shape))
        before = self.state
        self._state, out = self._step_fn(before, actions)
        next_step = self.autoreset_mode == AutoresetMode.NEXT_STEP
        # Same-step returns the observations after the restarts, next-step those reached and, for
        # the envs it resets now, those of the states they restart from.
        returned = before.env.obs if next_step else self._state.env.obs
        reached, returned, reward, terminated, truncated, nonfinite = (
            np.array(x)
            for x in jax.device_get(
                (out.obs, returned, out.reward, out.terminated, out.truncated, out.nonfinite)
            )
        )
        reward = reward.astype(np.float64)
        if next_step:
            resetting = self._autoreset
            if resetting.any():
                # These envs start the episode drawn in the previous step, without stepping.
                self._state = self._state.replace(
                    env=_where_envs(jnp.asarray(resetting), before.env, self._state.env)
                )
                reached[resetting] = returned[resetting]
                reward[resetting] = 0.0
                terminated[resetting] = truncated[resetting] = nonfinite[resetting] = False
            self._obs = reached.astype(np.float32)
            self._autoreset = terminated | truncated
            infos = {"nonfinite": nonfinite, "_nonfinite": np.ones(self.num_envs, np.bool_)}
        else:
            ended = terminated | truncated
            self._obs = returned.astype(np.float32)
            infos = {"nonfinite": nonfinite & ~ended, "_nonfinite": np.ones(self.num_envs, np.bool_)}
            if ended.any():
                final_obs = np.full(self.num_envs, None, dtype=object)
                for i in np.flatnonzero(ended):
                    final_obs[i] = reached[i].copy()
                infos["final_obs"], infos["_final_obs"] = final_obs, ended.copy()
                infos["final_info"] = {"nonfinite": nonfinite & ended, "_nonfinite": ended.copy()}
                infos["_final_info"] = ended.copy()
        return self._obs.copy(), reward, terminated, truncated, infos


# -- registration ----------------------------------------------------------------------------------


def register_all() -> list[str]:
    """Register every task as ``stmax/<task>-v0`` (idempotent); returns the ids."""
    ids = []
    for name in tasks.names():
        gid = env_id(name)
        if gid not in gymnasium.registry:
            gymnasium.register(
                id=gid,
                entry_point="tasks.gym:TaskEnv",
                vector_entry_point="tasks.gym:TaskVectorEnv",
                kwargs={"task_name": name},
            )
        ids.append(gid)
    return ids


register_all()

__all__ = ["TaskEnv", "TaskVectorEnv", "env_id", "register_all"]
