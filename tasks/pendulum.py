"""Pendulum (dm-control ``suite/pendulum.py``): swing up and hold a pole, sparse reward."""

from __future__ import annotations

import functools
from collections.abc import Mapping
from typing import Any, ClassVar

import jax
import jax.numpy as jnp
import numpy as np

from tasks import rewards
from tasks.base import ModelEdit, Task, disable_energy, mjx

_COSINE_BOUND = float(np.cos(np.deg2rad(8)))  # dm-control's _ANGLE_BOUND = 8 degrees


class Swingup(Task):
    domain = "pendulum"
    task = "swingup"
    time_limit = 20.0
    model_edits: ClassVar[tuple[ModelEdit, ...]] = (disable_energy(),)
    divergence_tolerance = 8e-7  # measured 3.9e-07

    # Model indices, looked up on first use (Task.__init__ already traces get_observation).
    @functools.cached_property
    def _ids(self) -> dict[str, int]:
        m = self.mj_model
        hinge = m.joint("hinge").id
        return {
            "pole": m.body("pole").id,
            "qpos": int(m.jnt_qposadr[hinge]),
            "dof": int(m.jnt_dofadr[hinge]),
        }

    def initialize_episode(self, key: jax.Array) -> tuple[mjx.Data, dict[str, jax.Array]]:
        # Hinge uniform in [-pi, pi); zero velocity (dm-control resets the data).
        angle = jax.random.uniform(key, (), minval=-np.pi, maxval=np.pi)
        return self.data_from(self.qpos0.at[self._ids["qpos"]].set(angle)), {}

    def get_observation(self, data: mjx.Data, aux: dict[str, jax.Array]) -> Mapping[str, Any]:
        ids = self._ids
        pole = data.xmat[ids["pole"]]
        return {
            "orientation": jnp.stack([pole[2, 2], pole[0, 2]]),
            "velocity": data.qvel[ids["dof"]:ids["dof"] + 1],
        }

    def get_reward(self, data: mjx.Data, aux: dict[str, jax.Array]) -> jax.Array:
        return rewards.tolerance(data.xmat[self._ids["pole"], 2, 2], bounds=(_COSINE_BOUND, 1))
