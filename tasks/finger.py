"""Finger (dm-control ``suite/finger.py``): spin the hinged body, or turn its tip into a target."""

from __future__ import annotations

import functools
from collections.abc import Mapping
from typing import Any, ClassVar

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from tasks.base import (
    ModelEdit,
    Task,
    count_contacts,
    mjx,
    randomize_limited_and_rotational_joints,
    solver_iterations,
)

_SPIN_VELOCITY = 15.0  # spinning faster than this (rad/s, clockwise) is rewarded
_EASY_TARGET_SIZE = 0.07
_HARD_TARGET_SIZE = 0.03
# The only geoms that can ever touch: the fingertip and the spinner's capsules (see `_contacts`).
_COLLIDING_GEOMS = ("fingertip", "cap1", "cap2")


def _contacts() -> ModelEdit:
    def apply(spec: mujoco.MjSpec) -> None:
        for geom in spec.geoms:
            if geom.name not in _COLLIDING_GEOMS:
                geom.contype = geom.conaffinity = 0

    return ModelEdit(
        "fingertip_spinner_contacts",
        "Only fingertip-cap1 and fingertip-cap2 are collision-checked (2 contacts instead of MJX's"
        " 30, and no SDF cylinder collisions). The rest cannot touch: the ground is below the"
        " finger's reach, the proximal link ends 0.07 short of the spinner, the decorations"
        " (cylinders) lie inside the capsules in the finger's plane, and proximal-distal is"
        " parent-filtered; dm-control runs never show other contacts.",
        apply,
    )


def _spin_settings() -> ModelEdit:
    def apply(spec: mujoco.MjSpec) -> None:
        damping = spec.joint("hinge").damping  # (3,) in MuJoCo 4: [linear, 0, 0] here
        spec.joint("hinge").damping = [0.03, damping[1], damping[2]]
        for site in ("target", "tip"):
            rgba = spec.site(site).rgba
            spec.site(site).rgba = [rgba[0], rgba[1], rgba[2], 0.0]

    return ModelEdit(
        "spin_settings",
        "dm-control's own per-task setting: Spin sets the hinge damping to 0.03 and hides the"
        " target and tip sites at every episode start.",
        apply,
    )


def _turn_settings(target_radius: float) -> ModelEdit:
    def apply(spec: mujoco.MjSpec) -> None:
        size = spec.site("target").size
        spec.site("target").size = [target_radius, size[1], size[2]]

    return ModelEdit(
        "target_size",
        f"dm-control's own per-task setting: Turn sets the target radius to {target_radius}.",
        apply,
    )


class _Finger(Task):
    domain = "finger"
    control_timestep = 0.02
    time_limit = 20.0

    @functools.cached_property
    def _sensor_adr(self) -> dict[str, int]:
        m = self.mj_model
        return {
            mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_SENSOR, i): int(m.sensor_adr[i])
            for i in range(m.nsensor)
        }

    def _sensor(self, data: mjx.Data, name: str, size: int = 1) -> jax.Array:
        adr = self._sensor_adr[name]
        return data.sensordata[adr:adr + size]

    def _random_joint_angles(self, key: jax.Array) -> jax.Array:
        """dm-control's ``_set_random_joint_angles``: redraw the joints until nothing touches."""

        def draw(carry):
            key, _ = carry
            key, sub = jax.random.split(key)
            return key, randomize_limited_and_rotational_joints(sub, self.mj_model, self.qpos0)

        def colliding(carry):
            return count_contacts(self.model, self._data0.replace(qpos=carry[1])) > 0

        return jax.lax.while_loop(colliding, draw, draw((key, self.qpos0)))[1]

    def _tip_position(self, data: mjx.Data) -> jax.Array:
        return self._sensor(data, "tip", 3)[::2] - self._sensor(data, "spinner", 3)[::2]

    def _common_observation(self, data: mjx.Data) -> dict[str, jax.Array]:
        return {
            "position": jnp.concatenate([
                self._sensor(data, "proximal"), self._sensor(data, "distal"),
                self._tip_position(data),
            ]),
            "velocity": jnp.concatenate([
                self._sensor(data, "proximal_velocity"), self._sensor(data, "distal_velocity"),
                self._sensor(data, "hinge_velocity"),
            ]),
            "touch": jnp.log1p(
                jnp.concatenate([self._sensor(data, "touchtop"), self._sensor(data, "touchbottom")])
            ),
        }


class Spin(_Finger):
    task = "spin"
    model_edits: ClassVar[tuple[ModelEdit, ...]] = (
        _spin_settings(), _contacts(), solver_iterations(10, 10)
    )
    divergence_tolerance = 6e-5  # measured 7.5e-6 (the suite's build), 2.5e-5 (the library's)

    def initialize_episode(self, key: jax.Array) -> tuple[mjx.Data, dict[str, jax.Array]]:
        return self.data_from(self._random_joint_angles(key)), {}

    def get_observation(self, data: mjx.Data, aux: dict[str, jax.Array]) -> Mapping[str, Any]:
        return self._common_observation(data)

    def get_reward(self, data: mjx.Data, aux: dict[str, jax.Array]) -> jax.Array:
        return jnp.where(self._sensor(data, "hinge_velocity")[0] <= -_SPIN_VELOCITY, 1.0, 0.0)


class _Turn(_Finger):
    target_radius: ClassVar[float]

    @functools.cached_property
    def _hinge_anchor(self) -> np.ndarray:
        d = mujoco.MjData(self.mj_model)
        mujoco.mj_forward(self.mj_model, d)
        return d.joint("hinge").xanchor.copy()

    @functools.cached_property
    def _spinner_radius(self) -> float:
        return float(self.mj_model.geom("cap1").size.sum())

    def default_aux(self) -> dict[str, jax.Array]:
        # target_pos: world position of the target site (dm-control's model.site_pos['target']).
        return {"target_pos": jnp.asarray(self.mj_model.site("target").pos, jnp.float32)}

    def aux_from_dm_control(self, physics: Any) -> dict[str, jax.Array]:
        return {"target_pos": jnp.asarray(physics.named.model.site_pos["target"], jnp.float32)}

    def prepare_render_model(self, mj_model: mujoco.MjModel, aux: dict[str, np.ndarray]) -> None:
        mj_model.site("target").pos[:] = np.asarray(aux["target_pos"])
        mj_model.site("target").size[0] = self.target_radius

    def initialize_episode(self, key: jax.Array) -> tuple[mjx.Data, dict[str, jax.Array]]:
        k_target, k_joints = jax.random.split(key)
        angle = jax.random.uniform(k_target, (), minval=-np.pi, maxval=np.pi)
        hinge = jnp.asarray(self._hinge_anchor, jnp.float32)
        target = hinge + self._spinner_radius * jnp.stack([jnp.sin(angle), 0.0, jnp.cos(angle)])
        target = target.at[1].set(self.mj_model.site("target").pos[1])
        return self.data_from(self._random_joint_angles(k_joints)), {"target_pos": target}

    def _target_position(self, data: mjx.Data, aux: dict[str, jax.Array]) -> jax.Array:
        # The target site is a world site: its xpos is its model position.
        return aux["target_pos"][::2] - self._sensor(data, "spinner", 3)[::2]

    def _dist_to_target(self, data: mjx.Data, aux: dict[str, jax.Array]) -> jax.Array:
        to_target = self._target_position(data, aux) - self._tip_position(data)
        return jnp.linalg.norm(to_target) - self.target_radius

    def get_observation(self, data: mjx.Data, aux: dict[str, jax.Array]) -> Mapping[str, Any]:
        obs = self._common_observation(data)
        obs["target_position"] = self._target_position(data, aux)
        obs["dist_to_target"] = self._dist_to_target(data, aux)
        return obs

    def get_reward(self, data: mjx.Data, aux: dict[str, jax.Array]) -> jax.Array:
        return jnp.where(self._dist_to_target(data, aux) <= 0, 1.0, 0.0)


class TurnEasy(_Turn):
    task = "turn_easy"
    target_radius = _EASY_TARGET_SIZE
    model_edits: ClassVar[tuple[ModelEdit, ...]] = (
        _turn_settings(_EASY_TARGET_SIZE), _contacts(), solver_iterations(10, 10)
    )
    divergence_tolerance = 9e-7  # measured 3.2e-7


class TurnHard(_Turn):
    task = "turn_hard"
    target_radius = _HARD_TARGET_SIZE
    model_edits: ClassVar[tuple[ModelEdit, ...]] = (
        _turn_settings(_HARD_TARGET_SIZE), _contacts(), solver_iterations(10, 10)
    )
    divergence_tolerance = 9e-7  # measured 3.2e-7 (the physics of turn_easy)
