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

`TaskVectorEnv` steps `tasks.batched.BatchedEnv` and uses gymnasium's *same-step* autoreset
(``metadata["autoreset_mode"] == AutoresetMode.SAME_STEP``): where an episode ends, the returned
observation is already the next episode's first one (drawn from the reset pool), the reached one is
in ``info["final_obs"]`` and ``info["_final_obs"]`` marks those envs.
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
    this step; the episode is then terminated with zero reward and observation).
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


class TaskVectorEnv(_HoldsState, VectorEnv):
    """``num_envs`` environments of a task as one `gymnasium.vector.VectorEnv` over `BatchedEnv`.

    Args:
      task_name: a name from `tasks.names()`.
      num_envs: batch size.
      pool_size: `BatchedEnv`'s reset pool (default ``max(num_envs, 256)``).

    Autoreset is *same-step*: ``step`` returns, for an env whose episode ended, the first
    observation of its next episode; ``info["final_obs"]`` (present when some episode ended) is an
    (E, obs_size) float32 array of the observations the step reached (for envs that did not end it
    equals the returned observation) and ``info["_final_obs"]`` the (E,) mask of ended envs. Info
    also carries ``"nonfinite"`` ((E,) bool: the physics of that env became non-finite this step and
    it was reset) and ``"nonfinite_count"`` ((E,) int: non-finite resets of each env since
    ``reset()``), each with its all-true ``_`` mask.
    """

    metadata: dict[str, Any] = {"autoreset_mode": AutoresetMode.SAME_STEP, "render_modes": []}

    def __init__(self, task_name: str, num_envs: int, pool_size: int | None = None, **kwargs: Any):
        if kwargs.pop("render_mode", None) is not None:
            raise ValueError("TaskVectorEnv does not render; use TaskEnv")
        if kwargs:
            raise TypeError(f"unexpected arguments {sorted(kwargs)}")
        self.task_name = task_name
        self.task = tasks.load(task_name)
        self.num_envs = int(num_envs)
        self.batched, self._reset_fn, self._step_fn = _batched_fns(
            task_name, self.num_envs, pool_size
        )
        self.single_observation_space, self.single_action_space = _spaces(self.task)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.render_mode = None
        self._state: BatchState | None = None
        self._nonfinite_count = np.zeros(self.num_envs, np.int64)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        self._state = self._reset_fn(_seed_key(self.np_random))
        self._nonfinite_count[:] = 0
        return np.asarray(self._state.env.obs, np.float32), {}

    def step(
        self, actions: Any
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        actions = jnp.asarray(np.asarray(actions, np.float32).reshape(self.action_space.shape))
        self._state, info = self._step_fn(self.state, actions)
        obs, final_obs, reward, terminated, truncated, nonfinite = jax.device_get((
            self._state.env.obs,
            info.obs,
            info.reward,
            info.terminated,
            info.truncated,
            info.nonfinite,
        ))
        terminated = np.asarray(terminated, np.bool_)
        truncated = np.asarray(truncated, np.bool_)
        nonfinite = np.asarray(nonfinite, np.bool_)
        self._nonfinite_count += nonfinite
        everywhere = np.ones(self.num_envs, np.bool_)
        infos = {
            "nonfinite": nonfinite,
            "_nonfinite": everywhere,
            "nonfinite_count": self._nonfinite_count.copy(),
            "_nonfinite_count": everywhere.copy(),
        }
        ended = terminated | truncated
        if ended.any():
            infos["final_obs"] = np.asarray(final_obs, np.float32)
            infos["_final_obs"] = ended
        return (
            np.asarray(obs, np.float32),
            np.asarray(reward, np.float32),
            terminated,
            truncated,
            infos,
        )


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
