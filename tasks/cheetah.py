"""Cheetah (dm-control ``suite/cheetah.py``): run forward, reward linear in speed up to 10 m/s."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, ClassVar

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from tasks import rewards
from tasks.base import ModelEdit, Task, mjx, solver_iterations

_RUN_SPEED = 10
_SETTLE_STEPS = 200


def floor_contacts_only() -> ModelEdit:
    def apply(spec: mujoco.MjSpec) -> None:
        for geom in spec.geoms:
            if geom.name != "ground":
                geom.conaffinity = 0  # contype stays 1: touches the ground (conaffinity 1) only

    return ModelEdit(
        "floor_contacts_only",
        "Body geoms collide with the ground only (16 contact slots instead of 35): MJX evaluates "
        "every candidate pair every step, and cheetah self-contacts do not occur in dm-control "
        "rollouts (0 of 735 contacts over 900 random-action steps).",
        apply,
    )


class Run(Task):
    domain = "cheetah"
    task = "run"
    time_limit = 10.0
    # solver_iterations(4, 4) has the same 10-step divergence and is 1.7x faster again, but its
    # reset distribution sits at the parity test's std-ratio bound (0.749 vs 0.751 uncapped).
    model_edits: ClassVar[tuple[ModelEdit, ...]] = (floor_contacts_only(), solver_iterations(8, 8))
    divergence_tolerance = 4e-5  # measured 1.7e-5 (the suite's build), 8.3e-6 (the library's)

    def setup(self) -> None:
        m = self.mj_model
        if m.nq != m.njnt:
            raise ValueError("cheetah: every joint must have one degree of freedom")
        sensor = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SENSOR, "torso_subtreelinvel")
        self._speed_adr = int(m.sensor_adr[sensor])
        limited = np.flatnonzero(m.jnt_limited == 1)
        self._limited_qpos = m.jnt_qposadr[limited]
        self._lower, self._upper = m.jnt_range[limited].T

    def initialize_episode(self, key: jax.Array) -> tuple[mjx.Data, dict[str, jax.Array]]:
        qpos = self.qpos0.at[self._limited_qpos].set(
            jax.random.uniform(key, self._lower.shape, minval=self._lower, maxval=self._upper)
        )
        # dm-control: reset (forward at qpos0), write qpos, then `physics.step(nstep=200)`, whose
        # first mj_step2 still uses the qpos0 position stage; zero control; then time = 0 and
        # mj_forward.
        d = self.data_from(self.qpos0).replace(qpos=qpos.astype(self.qpos0.dtype))
        zero = jnp.zeros((self.action_size,), d.ctrl.dtype)
        d = jax.lax.fori_loop(0, _SETTLE_STEPS, lambda _, d: self.physics_step(d, zero), d)
        d = mjx.forward(self.model, d.replace(time=jnp.zeros_like(d.time)))
        return d, {}

    def get_observation(self, data: mjx.Data, aux: dict[str, jax.Array]) -> Mapping[str, Any]:
        return {"position": data.qpos[1:], "velocity": data.qvel}

    def get_reward(self, data: mjx.Data, aux: dict[str, jax.Array]) -> jax.Array:
        speed = data.sensordata[self._speed_adr]
        return rewards.tolerance(
            speed, bounds=(_RUN_SPEED, float("inf")), margin=_RUN_SPEED,
            value_at_margin=0, sigmoid="linear",
        )
