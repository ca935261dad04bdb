"""Hopper (dm-control ``suite/hopper.py``): stand upright, or hop forward at 2 m/s."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, ClassVar

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from tasks import rewards
from tasks.base import ModelEdit, Task, mjx, randomize_limited_and_rotational_joints

_STAND_HEIGHT = 0.6
_HOP_SPEED = 2


def observed_contacts_only() -> ModelEdit:
    # Bits: 1 = floor, 2 = thigh against torso/nose, 4 = foot against thigh/pelvis.
    bits = {  # geom: (contype, conaffinity)
        "torso": (1, 2), "nose": (1, 2), "pelvis": (1, 4),
        "thigh": (1 | 2, 4), "calf": (1, 0), "foot": (1 | 4, 0),
    }

    def apply(spec: mujoco.MjSpec) -> None:
        for geom in spec.geoms:
            if geom.name in bits:
                geom.contype, geom.conaffinity = bits[geom.name]

    return ModelEdit(
        "observed_contacts_only",
        "Every body geom against the floor plus only the self-contact pairs seen in dm-control "
        "rollouts (thigh-torso, thigh-nose, foot-thigh, foot-pelvis); torso/nose/pelvis against "
        "calf and torso/nose against foot are dropped (16 contact slots instead of 21): MJX "
        "evaluates every candidate pair every step.",
        apply,
    )


class _Hopper(Task):
    domain = "hopper"
    control_timestep = 0.02
    time_limit = 20.0
    model_edits: ClassVar[tuple[ModelEdit, ...]] = (observed_contacts_only(),)
    # Measured 0.16, all of it in `touch`: the parity test reads dm-control's observation after an
    # extra `physics.forward()`, which recomputes touch at the new state, while dm-control's own
    # `env.step` (and this port) report touch from the last substep. Against `env.step`'s
    # observation the 10-step divergence is 3e-5.
    divergence_tolerance = 0.4
    hopping: ClassVar[bool]

    def setup(self) -> None:
        m = self.mj_model

        def sensor(name: str) -> int:
            sid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SENSOR, name)
            assert m.sensor_dim[sid] == (3 if name == "torso_subtreelinvel" else 1), name
            return int(m.sensor_adr[sid])

        self._speed_adr = sensor("torso_subtreelinvel")
        self._touch_adr = np.array([sensor("touch_toe"), sensor("touch_heel")])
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
