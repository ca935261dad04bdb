"""Humanoid (dm-control ``suite/humanoid.py``): a 21-joint humanoid stands (head above 1.4 m), walks
(1 m/s) or runs (10 m/s), from a random collision-free configuration."""

from __future__ import annotations

import functools
from collections.abc import Mapping
from typing import Any, ClassVar

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from tasks import rewards
from tasks.base import ModelEdit, Task, count_contacts, mjx, solver_iterations

_STAND_HEIGHT = 1.4
_WALK_SPEED = 1
_RUN_SPEED = 10
_EXTREMITIES = ("left_hand", "left_foot", "right_hand", "right_foot")
_OBSERVED_SENSOR = "torso_subtreelinvel"


def _observed_sensor_only() -> ModelEdit:
    def apply(spec: mujoco.MjSpec) -> None:
        for sensor in list(spec.sensors):
            if sensor.name != _OBSERVED_SENSOR:
                spec.delete(sensor)

    return ModelEdit(
        "observed_sensor_only",
        f"Only the {_OBSERVED_SENSOR} sensor is kept (1 of 34): the task reads no other, and sensors"
        " do not act on the physics, but MJX computes every sensor at every step (the 18 touch"
        " sensors each test every contact slot, the force/torque sensors need the constraint"
        " forces propagated through the tree).",
        apply,
    )


class _Humanoid(Task):
    """dm-control's ``Humanoid`` task. Its one parameter, the target speed (0: stand still), is
    carried in ``aux["move_speed"]`` rather than fixed in the traced code, so the three tasks
    compile to one and the same function (the persistent compilation cache then serves all three
    from one compile)."""

    domain = "humanoid"
    control_timestep = 0.025
    time_limit = 25.0
    model_edits: ClassVar[tuple[ModelEdit, ...]] = (_observed_sensor_only(), solver_iterations(16, 8))
    divergence_tolerance = 2e-4  # measured 8.2e-5
    move_speed: ClassVar[float]

    def default_aux(self) -> dict[str, jax.Array]:
        return {"move_speed": jnp.asarray(self.move_speed, jnp.float32)}

    def aux_from_dm_control(self, physics: Any) -> dict[str, jax.Array]:
        return self.default_aux()

    @functools.cached_property
    def _ids(self) -> dict[str, Any]:
        m = self.mj_model
        free = np.flatnonzero(m.jnt_type == mujoco.mjtJoint.mjJNT_FREE)
        hinges = np.flatnonzero(m.jnt_type == mujoco.mjtJoint.mjJNT_HINGE)
        if len(free) != 1 or len(free) + len(hinges) != m.njnt or not m.jnt_limited[hinges].all():
            raise ValueError("humanoid: expected one free joint and limited hinges")
        sensor = m.sensor("torso_subtreelinvel")
        return {
            "quat": int(m.jnt_qposadr[free[0]]) + 3,
            "hinge_qpos": m.jnt_qposadr[hinges],
            "hinge_range": m.jnt_range[hinges].T.astype(np.float32),
            "torso": m.body("torso").id,
            "head": m.body("head").id,
            "extremities": np.array([m.body(b).id for b in _EXTREMITIES]),
            "com_velocity": int(sensor.adr[0]),
        }

    def _random_configuration(self, key: jax.Array) -> jax.Array:
        """dm-control's ``randomize_limited_and_rotational_joints`` on this model: every hinge
        uniform in its range; the root's orientation ``rand(4)`` normalised (uniform entries in
        [0, 1), as dm-control draws it), its position kept."""
        ids = self._ids
        k_quat, k_hinges = jax.random.split(key)
        quat = jax.random.uniform(k_quat, (4,))
        lo, hi = ids["hinge_range"]
        hinges = jax.random.uniform(k_hinges, lo.shape, minval=lo, maxval=hi)
        qpos = self.qpos0.at[ids["quat"]:ids["quat"] + 4].set(quat / jnp.linalg.norm(quat))
        return qpos.at[ids["hinge_qpos"]].set(hinges)

    def initialize_episode(self, key: jax.Array) -> tuple[mjx.Data, dict[str, jax.Array]]:
        # Redraw until nothing touches (dm-control: ``physics.data.ncon > 0``).
        def draw(carry):
            key, _ = carry
            key, sub = jax.random.split(key)
            return key, self._random_configuration(sub)

        def penetrating(carry):
            return count_contacts(self.model, self._data0.replace(qpos=carry[1])) > 0

        qpos = jax.lax.while_loop(penetrating, draw, draw((key, self.qpos0)))[1]
        return self.data_from(qpos), self.default_aux()

    def _com_velocity(self, data: mjx.Data) -> jax.Array:
        adr = self._ids["com_velocity"]
        return data.sensordata[adr:adr + 3]

    def get_observation(self, data: mjx.Data, aux: dict[str, jax.Array]) -> Mapping[str, Any]:
        ids = self._ids
        torso_frame = data.xmat[ids["torso"]]
        to_limbs = data.xpos[ids["extremities"]] - data.xpos[ids["torso"]]
        return {
            "joint_angles": data.qpos[7:],
            "head_height": data.xpos[ids["head"], 2],
            "extremities": (to_limbs @ torso_frame).ravel(),
            "torso_vertical": torso_frame[2],
            "com_velocity": self._com_velocity(data),
            "velocity": data.qvel,
        }

    def get_reward(self, data: mjx.Data, aux: dict[str, jax.Array]) -> jax.Array:
        ids = self._ids
        standing = rewards.tolerance(data.xpos[ids["head"], 2], bounds=(_STAND_HEIGHT, float("inf")),
                                     margin=_STAND_HEIGHT / 4)
        upright = rewards.tolerance(data.xmat[ids["torso"], 2, 2], bounds=(0.9, float("inf")),
                                    sigmoid="linear", margin=1.9, value_at_margin=0)
        stand_reward = standing * upright
        small_control = rewards.tolerance(data.ctrl, margin=1, value_at_margin=0,
                                          sigmoid="quadratic").mean()
        small_control = (4 + small_control) / 5
        horizontal_velocity = self._com_velocity(data)[:2]
        dont_move = rewards.tolerance(horizontal_velocity, margin=2).mean()
        # dm-control's move term, tolerance(|v|, bounds=(s, inf), margin=s, sigmoid="linear",
        # value_at_margin=0), is |v| / s clipped to [0, 1] for a target speed s > 0.
        speed = aux["move_speed"]
        move = jnp.clip(jnp.linalg.norm(horizontal_velocity) / jnp.maximum(speed, 1e-6), 0.0, 1.0)
        return small_control * stand_reward * jnp.where(speed == 0, dont_move, (5 * move + 1) / 6)


class Stand(_Humanoid):
    task = "stand"
    move_speed = 0


class Walk(_Humanoid):
    task = "walk"
    move_speed = _WALK_SPEED


class Run(_Humanoid):
    task = "run"
    move_speed = _RUN_SPEED
