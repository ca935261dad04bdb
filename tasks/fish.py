"""Fish (dm-control ``suite/fish.py``): a fish in a fluid (MuJoCo's inertia-box drag and lift, no
gravity, no constraints): turn upright, or swim its mouth to a random target."""

from __future__ import annotations

import functools
from collections.abc import Mapping
from typing import Any, ClassVar

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from tasks import rewards
from tasks.base import ModelEdit, Task, mjx

_JOINTS = ("tail1", "tail_twist", "tail2", "finright_roll", "finright_pitch", "finleft_roll",
           "finleft_pitch")


def _no_collision_geoms() -> ModelEdit:
    def apply(spec: mujoco.MjSpec) -> None:
        for geom in spec.geoms:
            geom.contype = geom.conaffinity = 0

    return ModelEdit(
        "no_collision_geoms",
        "No geom is collision-checked: dm-control's model disables constraints (flag"
        " constraint=\"disable\"), so MuJoCo never computes a contact, but MJX builds collision"
        " functions from contype/conaffinity alone and has none for ellipsoid-box.",
        apply,
        required=True,
    )


class _Fish(Task):
    domain = "fish"
    control_timestep = 0.04
    time_limit = 40.0
    model_edits: ClassVar[tuple[ModelEdit, ...]] = (_no_collision_geoms(),)

    @functools.cached_property
    def _ids(self) -> dict[str, Any]:
        m = self.mj_model
        return {
            "joints": np.array([m.joint(j).qposadr[0] for j in _JOINTS]),
            "root": int(m.joint("root").qposadr[0]),
            "torso": m.body("torso").id,
            "mouth": m.geom("mouth").id,
            "target": m.geom("target").id,
        }

    def _initial_qpos(self, key: jax.Array) -> jax.Array:
        """A uniformly random orientation and every joint uniform in [-0.2, 0.2]."""
        ids = self._ids
        k_quat, k_joints = jax.random.split(key)
        quat = jax.random.normal(k_quat, (4,))
        qpos = self.qpos0.at[ids["root"] + 3:ids["root"] + 7].set(quat / jnp.linalg.norm(quat))
        angles = jax.random.uniform(k_joints, (len(_JOINTS),), minval=-0.2, maxval=0.2)
        return qpos.at[ids["joints"]].set(angles)

    def _upright(self, data: mjx.Data) -> jax.Array:
        return data.xmat[self._ids["torso"], 2, 2]

    def _joint_angles(self, data: mjx.Data) -> jax.Array:
        return data.qpos[self._ids["joints"]]


class Upright(_Fish):
    task = "upright"
    divergence_tolerance = 3e-6  # measured 1.1e-6

    def initialize_episode(self, key: jax.Array) -> tuple[mjx.Data, dict[str, jax.Array]]:
        return self.data_from(self._initial_qpos(key)), {}

    def prepare_render_model(self, mj_model: mujoco.MjModel, aux: dict[str, np.ndarray]) -> None:
        mj_model.geom_rgba[self._ids["target"], 3] = 0  # dm-control hides the target here

    def get_observation(self, data: mjx.Data, aux: dict[str, jax.Array]) -> Mapping[str, Any]:
        return {
            "joint_angles": self._joint_angles(data),
            "upright": self._upright(data),
            "velocity": data.qvel,
        }

    def get_reward(self, data: mjx.Data, aux: dict[str, jax.Array]) -> jax.Array:
        return rewards.tolerance(self._upright(data), bounds=(1, 1), margin=1)


class Swim(_Fish):
    task = "swim"
    divergence_tolerance = 2e-6  # measured 7.0e-7

    def default_aux(self) -> dict[str, jax.Array]:
        # target_pos: (3,) world position of the target geom (dm-control's model.geom_pos['target']).
        return {"target_pos": jnp.asarray(self.mj_model.geom_pos[self._ids["target"]], jnp.float32)}

    def aux_from_dm_control(self, physics: Any) -> dict[str, jax.Array]:
        return {"target_pos": jnp.asarray(physics.named.model.geom_pos["target"], jnp.float32)}

    def prepare_render_model(self, mj_model: mujoco.MjModel, aux: dict[str, np.ndarray]) -> None:
        mj_model.geom_pos[self._ids["target"]] = np.asarray(aux["target_pos"])

    def initialize_episode(self, key: jax.Array) -> tuple[mjx.Data, dict[str, jax.Array]]:
        k_qpos, k_target = jax.random.split(key)
        target = jax.random.uniform(k_target, (3,), minval=jnp.array([-0.4, -0.4, 0.1]),
                                    maxval=jnp.array([0.4, 0.4, 0.3]))
        return self.data_from(self._initial_qpos(k_qpos)), {"target_pos": target}

    def _mouth_to_target(self, data: mjx.Data, aux: dict[str, jax.Array]) -> jax.Array:
        """The target in the mouth's frame (the target geom hangs off the world body)."""
        mouth = self._ids["mouth"]
        return (aux["target_pos"] - data.geom_xpos[mouth]) @ data.geom_xmat[mouth]

    def get_observation(self, data: mjx.Data, aux: dict[str, jax.Array]) -> Mapping[str, Any]:
        return {
            "joint_angles": self._joint_angles(data),
            "upright": self._upright(data),
            "target": self._mouth_to_target(data, aux),
            "velocity": data.qvel,
        }

    def get_reward(self, data: mjx.Data, aux: dict[str, jax.Array]) -> jax.Array:
        m = self.mj_model
        radii = float(m.geom_size[self._ids["mouth"], 0] + m.geom_size[self._ids["target"], 0])
        in_target = rewards.tolerance(jnp.linalg.norm(self._mouth_to_target(data, aux)),
                                      bounds=(0, radii), margin=2 * radii)
        is_upright = 0.5 * (self._upright(data) + 1)
        return (7 * in_target + is_upright) / 8
