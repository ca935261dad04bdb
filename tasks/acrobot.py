"""Acrobot (dm-control ``suite/acrobot.py``): swing up and balance a two-link arm, smooth or sparse
reward."""

from __future__ import annotations

import functools
from collections.abc import Mapping
from typing import Any, ClassVar

import jax
import jax.numpy as jnp
import numpy as np

from tasks import rewards
from tasks.base import ModelEdit, Task, disable_energy, mjx


class Swingup(Task):
    domain = "acrobot"
    task = "swingup"
    time_limit = 10.0
    model_edits: ClassVar[tuple[ModelEdit, ...]] = (disable_energy(),)
    divergence_tolerance = 2e-6  # measured 6.7e-07
    sparse: ClassVar[bool] = False  # sparse: 1 inside the target, else 0 (tolerance margin 0)

    # Model indices, looked up on first use (Task.__init__ already traces get_observation).
    @functools.cached_property
    def _ids(self) -> dict[str, Any]:
        m = self.mj_model
        target = m.site("target").id
        return {
            "arms": np.array([m.body("upper_arm").id, m.body("lower_arm").id]),
            "qpos": np.array([m.jnt_qposadr[m.joint(j).id] for j in ("shoulder", "elbow")]),
            "target": target,
            "tip": m.site("tip").id,
            "target_radius": float(m.site_size[target, 0]),
        }

    def initialize_episode(self, key: jax.Array) -> tuple[mjx.Data, dict[str, jax.Array]]:
        # Shoulder and elbow uniform in [-pi, pi); zero velocity (dm-control resets the data).
        angles = jax.random.uniform(key, (2,), minval=-np.pi, maxval=np.pi)
        qpos = self.qpos0.at[self._ids["qpos"]].set(angles)
        return self.data_from(qpos), {}

    def get_observation(self, data: mjx.Data, aux: dict[str, jax.Array]) -> Mapping[str, Any]:
        # orientations: horizontal (xz) of both arms, then vertical (zz).
        arms = data.xmat[self._ids["arms"]]
        return {
            "orientations": jnp.concatenate([arms[:, 0, 2], arms[:, 2, 2]]),
            "velocity": data.qvel,
        }

    def get_reward(self, data: mjx.Data, aux: dict[str, jax.Array]) -> jax.Array:
        ids = self._ids
        to_target = jnp.linalg.norm(data.site_xpos[ids["target"]] - data.site_xpos[ids["tip"]])
        return rewards.tolerance(to_target, bounds=(0, ids["target_radius"]),
                                 margin=0 if self.sparse else 1)


class SwingupSparse(Swingup):
    task = "swingup_sparse"
    sparse = True
