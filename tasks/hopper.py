"""Hopper (dm-control ``suite/hopper.py``): stand upright, or hop forward at 2 m/s."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, ClassVar

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from tasks import rewards
from tasks.base import (
    ModelEdit,
    Task,
    mjx,
    randomize_limited_and_rotational_joints,
    solver_iterations,
)

_STAND_HEIGHT = 0.6
_HOP_SPEED = 2


class _Hopper(Task):
    domain = "hopper"
    control_timestep = 0.02
    time_limit = 20.0
    # Self-contacts do occur (thigh-torso, thigh-nose, foot-thigh, foot-pelvis in dm-control
    # rollouts); dropping only the never-seen pairs (21 -> 16 contact slots) measured <= 1.1x, so
    # the contact set is dm-control's.
    model_edits: ClassVar[tuple[ModelEdit, ...]] = (solver_iterations(8, 8),)
    divergence_tolerance = 1e-4  # measured 2.9e-05 (against env.step's own observation)
    hopping: ClassVar[bool]

    def setup(self) -> None:
        m = self.mj_model

        def sensor(name: str, dim: int) -> int:
            sid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SENSOR, name)
            if sid < 0 or m.sensor_dim[sid] != dim:
                raise ValueError(f"hopper: sensor {name!r} missing or not {dim}-dimensional")
            return int(m.sensor_adr[sid])

        self._speed_adr = sensor("torso_subtreelinvel", 3)  # x of the subtree linear velocity
        self._touch_adr = np.array([sensor("touch_toe", 1), sensor("touch_heel", 1)])
        self._torso = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "torso")
        self._foot = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "foot")

    def initialize_episode(self, key: jax.Array) -> tuple[mjx.Data, dict[str, jax.Array]]:
        qpos = randomize_limited_and_rotational_joints(key, self.mj_model, self.qpos0)
        return self.data_from(qpos), {}

    def get_observation(self, data: mjx.Data, aux: dict[str, jax.Array]) -> Mapping[str, Any]:
        touch = jnp.log1p(data.sensordata[self._touch_adr])
        return {"position": data.qpos[1:], "velocity": data.qvel, "touch": touch}

    def get_reward(self, data: mjx.Data, aux: dict[str, jax.Array]) -> jax.Array:
        height = data.xipos[self._torso, 2] - data.xipos[self._foot, 2]
        standing = rewards.tolerance(height, (_STAND_HEIGHT, 2))
        if self.hopping:
            hopping = rewards.tolerance(
                data.sensordata[self._speed_adr], bounds=(_HOP_SPEED, float("inf")),
                margin=_HOP_SPEED / 2, value_at_margin=0.5, sigmoid="linear",
            )
            return standing * hopping
        small_control = rewards.tolerance(
            data.ctrl, margin=1, value_at_margin=0, sigmoid="quadratic"
        ).mean()
        return standing * (small_control + 4) / 5


class Stand(_Hopper):
    task = "stand"
    hopping = False


class Hop(_Hopper):
    task = "hop"
    hopping = True
