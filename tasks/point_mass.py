"""Point mass (dm-control ``suite/point_mass.py``): steer a planar mass to a fixed target."""

from __future__ import annotations

import functools
from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp

from tasks import rewards
from tasks.base import Task, mjx, randomize_limited_and_rotational_joints


class Easy(Task):
    """The easy task: actuator gains are not randomized (dm-control ``randomize_gains=False``)."""

    domain = "point_mass"
    task = "easy"
    time_limit = 20.0
    divergence_tolerance = 5e-8  # measured 2.0e-08

    # Model indices, looked up on first use (Task.__init__ already traces get_observation).
    @functools.cached_property
    def _ids(self) -> dict[str, Any]:
        m = self.mj_model
        target = m.geom("target").id
        return {
            "target": target,
            "mass": m.geom("pointmass").id,
            "target_size": float(m.geom_size[target, 0]),
        }

    def initialize_episode(self, key: jax.Array) -> tuple[mjx.Data, dict[str, jax.Array]]:
        # Both (limited) slides uniform in their range; zero velocity.
        qpos = randomize_limited_and_rotational_joints(key, self.mj_model, self.qpos0)
        return self.data_from(qpos), {}

    def get_observation(self, data: mjx.Data, aux: dict[str, jax.Array]) -> Mapping[str, Any]:
        return {"position": data.qpos, "velocity": data.qvel}

    def get_reward(self, data: mjx.Data, aux: dict[str, jax.Array]) -> jax.Array:
        ids = self._ids
        dist = jnp.linalg.norm(data.geom_xpos[ids["target"]] - data.geom_xpos[ids["mass"]])
        size = ids["target_size"]
        near_target = rewards.tolerance(dist, bounds=(0, size), margin=size)
        control_reward = rewards.tolerance(
            data.ctrl, margin=1, value_at_margin=0, sigmoid="quadratic"
        ).mean()
        small_control = (control_reward + 4) / 5
        return near_target * small_control
