"""Planar walker (dm-control ``suite/walker.py``): stand, walk (1 m/s) and run (8 m/s)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, ClassVar

import jax
import jax.numpy as jnp
import mujoco

from tasks import rewards
from tasks.base import (
    ModelEdit,
    Task,
    mjx,
    randomize_limited_and_rotational_joints,
    solver_iterations,
)

_STAND_HEIGHT = 1.2
_WALK_SPEED = 1
_RUN_SPEED = 8


class _Walker(Task):
    domain = "walker"
    control_timestep = 0.025
    time_limit = 25.0
    model_edits: ClassVar[tuple[ModelEdit, ...]] = (solver_iterations(8, 8),)
    divergence_tolerance = 3e-3  # measured 1.35e-3
    move_speed: ClassVar[float]

    def setup(self) -> None:
        m = self.mj_model
        sensor = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SENSOR, "torso_subtreelinvel")
        self._speed_adr = int(m.sensor_adr[sensor])
        self._torso = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "torso")

    def initialize_episode(self, key: jax.Array) -> tuple[mjx.Data, dict[str, jax.Array]]:
        qpos = randomize_limited_and_rotational_joints(key, self.mj_model, self.qpos0)
        return self.data_from(qpos), {}

    def get_observation(self, data: mjx.Data, aux: dict[str, jax.Array]) -> Mapping[str, Any]:
        # orientations: (xx, xz) of every body's xmat but the world's.
        orientations = jnp.stack([data.xmat[1:, 0, 0], data.xmat[1:, 0, 2]], -1).ravel()
        return {
            "orientations": orientations,
            "height": data.xpos[self._torso, 2],
            "velocity": data.qvel,
        }

    def get_reward(self, data: mjx.Data, aux: dict[str, jax.Array]) -> jax.Array:
        standing = rewards.tolerance(
            data.xpos[self._torso, 2], bounds=(_STAND_HEIGHT, float("inf")),
            margin=_STAND_HEIGHT / 2,
        )
        upright = (1 + data.xmat[self._torso, 2, 2]) / 2
        stand_reward = (3 * standing + upright) / 4
        if self.move_speed == 0:
            return stand_reward
        move_reward = rewards.tolerance(
            data.sensordata[self._speed_adr], bounds=(self.move_speed, float("inf")),
            margin=self.move_speed / 2, value_at_margin=0.5, sigmoid="linear",
        )
        return stand_reward * (5 * move_reward + 1) / 6


class Stand(_Walker):
    task = "stand"
    move_speed = 0


class Walk(_Walker):
    task = "walk"
    move_speed = _WALK_SPEED


class Run(_Walker):
    task = "run"
    move_speed = _RUN_SPEED
