"""Ball-in-cup (dm-control ``suite/ball_in_cup.py``): swing the ball on its string into the cup."""

from __future__ import annotations

import functools
from collections.abc import Mapping
from typing import Any, ClassVar

import jax
import jax.numpy as jnp
import mujoco

from tasks.base import ModelEdit, Task, count_contacts, mjx, solver_iterations


def _no_cup_ground_contacts() -> ModelEdit:
    def apply(spec: mujoco.MjSpec) -> None:
        # ground: type/affinity 1; cup: 2 (so cup-ground never match); ball: 3 (touches both).
        for geom in spec.geoms:
            if geom.name.startswith("cup_part"):
                geom.contype = geom.conaffinity = 2
            elif geom.name == "ball":
                geom.contype = geom.conaffinity = 3

    return ModelEdit(
        "no_cup_ground_contacts",
        "The five cup capsules are not collision-checked against the ground (6 contacts instead of"
        " 16): the cup hangs on a stiff, overdamped spring (20 N/m, 5 N motor) whose full travel"
        " keeps it more than 0.15 above the ground; dm-control runs never show such a contact.",
        apply,
    )


class Catch(Task):
    domain = "ball_in_cup"
    task = "catch"
    control_timestep = 0.02
    time_limit = 20.0
    model_edits: ClassVar[tuple[ModelEdit, ...]] = (
        _no_cup_ground_contacts(), solver_iterations(10, 10)
    )
    divergence_tolerance = 4e-6  # measured 1.3e-6

    @functools.cached_property
    def _ids(self) -> dict[str, int]:
        m = self.mj_model
        return {
            "ball_x": int(m.joint("ball_x").qposadr[0]),
            "ball_z": int(m.joint("ball_z").qposadr[0]),
            "target": m.site("target").id,
            "ball": m.body("ball").id,
        }

    def initialize_episode(self, key: jax.Array) -> tuple[mjx.Data, dict[str, jax.Array]]:
        ids = self._ids

        def draw(carry):
            key, qpos = carry
            key, kx, kz = jax.random.split(key, 3)
            qpos = qpos.at[ids["ball_x"]].set(jax.random.uniform(kx, (), minval=-0.2, maxval=0.2))
            qpos = qpos.at[ids["ball_z"]].set(jax.random.uniform(kz, (), minval=0.2, maxval=0.5))
            return key, qpos

        def penetrating(carry):
            return count_contacts(self.model, self._data0.replace(qpos=carry[1])) > 0

        qpos = jax.lax.while_loop(penetrating, draw, draw((key, self.qpos0)))[1]
        return self.data_from(qpos), {}

    def get_observation(self, data: mjx.Data, aux: dict[str, jax.Array]) -> Mapping[str, Any]:
        return {"position": data.qpos, "velocity": data.qvel}

    def get_reward(self, data: mjx.Data, aux: dict[str, jax.Array]) -> jax.Array:
        ids = self._ids
        ball_to_target = data.site_xpos[ids["target"], ::2] - data.xpos[ids["ball"], ::2]
        target_size = self.mj_model.site_size[ids["target"], ::2]
        ball_size = self.mj_model.geom("ball").size[0]
        return jnp.where(jnp.all(jnp.abs(ball_to_target) < target_size - ball_size), 1.0, 0.0)
