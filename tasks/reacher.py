"""Reacher (dm-control ``suite/reacher.py``): touch a random target with a two-link arm."""

from __future__ import annotations

import functools
from collections.abc import Mapping
from typing import Any, ClassVar

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from tasks import rewards
from tasks.base import Task, mjx, randomize_limited_and_rotational_joints


class _Reacher(Task):
    domain = "reacher"
    time_limit = 20.0
    # dm-control's own per-task setting (it writes model.geom_size['target', 0] at every reset):
    # a class constant used by the reward and written into the render model; the MJX model keeps
    # the XML's size, which no computation reads.
    target_size: ClassVar[float]

    # Model indices, looked up on first use (Task.__init__ already traces get_observation).
    @functools.cached_property
    def _ids(self) -> dict[str, Any]:
        m = self.mj_model
        finger = m.geom("finger").id
        return {
            "target": m.geom("target").id,
            "finger": finger,
            "finger_size": float(m.geom_size[finger, 0]),
        }

    def default_aux(self) -> dict[str, jax.Array]:
        # target_pos: (2,) x, y of the target geom (dm-control's model.geom_pos['target', :2]).
        return {"target_pos": jnp.zeros((2,), jnp.float32)}

    def initialize_episode(self, key: jax.Array) -> tuple[mjx.Data, dict[str, jax.Array]]:
        # Shoulder uniform in [-pi, pi], wrist uniform in its range, zero velocity; target at a
        # uniform angle in [0, 2pi) and a uniform radius in [0.05, 0.2).
        k_joints, k_angle, k_radius = jax.random.split(key, 3)
        qpos = randomize_limited_and_rotational_joints(
            k_joints, self.mj_model, self.qpos0
        )
        angle = jax.random.uniform(k_angle, (), minval=0, maxval=2 * np.pi)
        radius = jax.random.uniform(k_radius, (), minval=0.05, maxval=0.20)
        target_pos = jnp.stack([radius * jnp.sin(angle), radius * jnp.cos(angle)])
        return self.data_from(qpos), {"target_pos": target_pos.astype(jnp.float32)}

    def aux_from_dm_control(self, physics: Any) -> dict[str, jax.Array]:
        pos = np.asarray(physics.named.model.geom_pos["target", :2], np.float32)
        return {"target_pos": jnp.asarray(pos)}

    def prepare_render_model(self, mj_model: mujoco.MjModel, aux: dict[str, np.ndarray]) -> None:
        target = self._ids["target"]
        mj_model.geom_pos[target, :2] = np.asarray(aux["target_pos"])
        mj_model.geom_size[target, 0] = self.target_size

    def _finger_to_target(self, data: mjx.Data, aux: dict[str, jax.Array]) -> jax.Array:
        # The target geom hangs off the world body, so its xpos is its geom_pos.
        return aux["target_pos"] - data.geom_xpos[self._ids["finger"], :2]

    def get_observation(self, data: mjx.Data, aux: dict[str, jax.Array]) -> Mapping[str, Any]:
        return {
            "position": data.qpos,
            "to_target": self._finger_to_target(data, aux),
            "velocity": data.qvel,
        }

    def get_reward(self, data: mjx.Data, aux: dict[str, jax.Array]) -> jax.Array:
        radii = self.target_size + self._ids["finger_size"]
        dist = jnp.linalg.norm(self._finger_to_target(data, aux))
        return rewards.tolerance(dist, bounds=(0, radii))


class Easy(_Reacher):
    task = "easy"
    target_size = 0.05  # dm-control's _BIG_TARGET
    divergence_tolerance = 9e-7  # measured 3.2e-7 (both builds)


class Hard(_Reacher):
    task = "hard"
    target_size = 0.015  # dm-control's _SMALL_TARGET
    divergence_tolerance = 9e-7  # measured 3.2e-7 (both builds)
