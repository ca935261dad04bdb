"""Swimmer (dm-control ``suite/swimmer.py``): an n-link swimmer in a viscous fluid reaches a target.

The model is the one dm-control generates (``swimmer.get_model_and_assets(n_links)``). Its fluid
forces come from ``option density`` (no viscosity, no ``fluidshape``), i.e. MuJoCo's inertia-box
fluid model, which MJX implements (``mjx/_src/passive.py``).
"""

from __future__ import annotations

import functools
from collections.abc import Mapping
from typing import Any, ClassVar

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from tasks import rewards
from tasks.base import ModelEdit, Task, mjx, randomize_limited_and_rotational_joints

_CLOSE_TARGET_PROBABILITY = 0.2
_CLOSE_TARGET_BOX = 0.3  # a close target: x, y ~ U(-0.3, 0.3)
_FAR_TARGET_BOX = 2.0    # otherwise x, y ~ U(-2, 2)
_BODY_VELOCITIES_START = 12  # sensordata[12:]: head velocimeter, gyro, then each segment's


def _no_collision_geoms() -> ModelEdit:
    def apply(spec: mujoco.MjSpec) -> None:
        for geom in spec.geoms:
            geom.contype = geom.conaffinity = 0

    return ModelEdit(
        "no_collision_geoms",
        "Every geom's contype and conaffinity set to 0. The XML disables contacts (<flag"
        ' contact="disable"/>), so no pair ever collides in dm-control, but MJX checks every geom'
        " pair's collision function when it loads the model and has none for ellipsoid-box (head"
        " against the segments' inertial boxes).",
        apply,
        required=True,
    )


class _Swimmer(Task):
    domain = "swimmer"
    control_timestep = 0.03
    time_limit = 30.0
    model_edits: ClassVar[tuple[ModelEdit, ...]] = (_no_collision_geoms(),)

    @functools.cached_property
    def _ids(self) -> dict[str, Any]:
        m = self.mj_model
        target = m.geom("target").id
        return {
            "head": m.body("head").id,
            "nose": m.geom("nose").id,
            "target": target,
            "target_z": float(m.geom_pos[target, 2]),
            "target_size": float(m.geom_size[target, 0]),
        }

    def default_aux(self) -> dict[str, jax.Array]:
        # target_pos: (2,) x, y of the target geom (dm-control's model.geom_pos['target', :2]).
        return {"target_pos": jnp.zeros((2,), jnp.float32)}

    def aux_from_dm_control(self, physics: Any) -> dict[str, jax.Array]:
        return {"target_pos": jnp.asarray(physics.named.model.geom_pos["target", :2], jnp.float32)}

    def prepare_render_model(self, mj_model: mujoco.MjModel, aux: dict[str, np.ndarray]) -> None:
        xy = np.asarray(aux["target_pos"])
        mj_model.geom("target").pos[:2] = xy
        mj_model.light("target_light").pos[:2] = xy

    def initialize_episode(self, key: jax.Array) -> tuple[mjx.Data, dict[str, jax.Array]]:
        # Head orientation ~ U(-pi, pi), every joint uniform in its range, root position 0, zero
        # velocity; the target close (prob. 0.2, box 0.3) or far (box 2), x, y uniform in the box.
        k_joints, k_close, k_target = jax.random.split(key, 3)
        qpos = randomize_limited_and_rotational_joints(k_joints, self.mj_model, self.qpos0)
        close = jax.random.uniform(k_close, ()) < _CLOSE_TARGET_PROBABILITY
        box = jnp.where(close, _CLOSE_TARGET_BOX, _FAR_TARGET_BOX)
        target = box * jax.random.uniform(k_target, (2,), minval=-1.0, maxval=1.0)
        return self.data_from(qpos), {"target_pos": target.astype(jnp.float32)}

    def _nose_to_target(self, data: mjx.Data, aux: dict[str, jax.Array]) -> jax.Array:
        # The target geom hangs off the world body: its xpos is its model position (aux, z fixed).
        ids = self._ids
        target = jnp.concatenate([aux["target_pos"], jnp.full((1,), ids["target_z"], jnp.float32)])
        return ((target - data.geom_xpos[ids["nose"]]) @ data.xmat[ids["head"]])[:2]

    def get_observation(self, data: mjx.Data, aux: dict[str, jax.Array]) -> Mapping[str, Any]:
        # body_velocities: local x, y linear and z angular velocity of the head and every segment.
        velocities = data.sensordata[_BODY_VELOCITIES_START:].reshape(-1, 6)[:, (0, 1, 5)]
        return {
            "joints": data.qpos[3:],
            "to_target": self._nose_to_target(data, aux),
            "body_velocities": velocities.ravel(),
        }

    def get_reward(self, data: mjx.Data, aux: dict[str, jax.Array]) -> jax.Array:
        size = self._ids["target_size"]
        dist = jnp.linalg.norm(self._nose_to_target(data, aux))
        return rewards.tolerance(dist, bounds=(0, size), margin=5 * size, sigmoid="long_tail")


class Swimmer6(_Swimmer):
    task = "swimmer6"
    model_args = (6,)  # dm-control's n_joints: the number of bodies
    divergence_tolerance = 2e-5  # measured 3.1e-6 (the suite's build), 8.2e-6 (the library's)


class Swimmer15(_Swimmer):
    task = "swimmer15"
    model_args = (15,)
    # measured 5.4e-4: float32 solves of a mass matrix with condition number ~1.5e5 (docs/tasks/swimmer.md)
    divergence_tolerance = 1.5e-3
