"""Planar manipulator (dm-control ``suite/manipulator.py``): bring the ball to a target with a
four-joint arm and a two-finger hand (``bring_ball``, fully observable)."""

from __future__ import annotations

import functools
from collections.abc import Mapping
from typing import Any, ClassVar

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from tasks import rewards
from tasks.base import ModelEdit, Task, count_contacts, mjx, solver_iterations

_CLOSE = 0.01  # distance below which the ball is at the target
_P_IN_HAND = 0.1  # probability of an object-in-hand initial state
_P_IN_TARGET = 0.1  # probability of an object-in-target initial state
_ARM_JOINTS = ("arm_root", "arm_shoulder", "arm_elbow", "arm_wrist", "finger", "fingertip", "thumb",
               "thumbtip")
_TOUCH_SENSORS = ("palm_touch", "finger_touch", "thumb_touch", "fingertip_touch", "thumbtip_touch")

# Farthest any arm geom's surface gets from the shoulder (joint-space search; every limit respected).
_ARM_REACH = 0.5655


def _contacts() -> ModelEdit:
    def apply(spec: mujoco.MjSpec) -> None:
        spec.geom("background").contype = spec.geom("background").conaffinity = 0
        for wall in ("wall1", "wall2"):  # bit 2: the walls; the ball has bits 1 and 2, the rest 1
            spec.geom(wall).contype = spec.geom(wall).conaffinity = 2
        spec.geom("ball").contype = spec.geom("ball").conaffinity = 3
        for tip in ("fingertip", "thumbtip"):
            spec.add_exclude(bodyname1="hand", bodyname2=tip)

    return ModelEdit(
        "no_unreachable_contacts",
        "Pairs that cannot touch are not collision-checked (88 contact slots instead of 173): the"
        " background plane (0.2 behind the plane all bodies move in), the walls against the arm"
        f" (its surface reaches at most {_ARM_REACH} from the shoulder, the walls are 0.5657"
        " away; the ball still meets them), and the finger and thumb tips against the palm"
        " (2.2 cm apart or more across the joint ranges). dm-control runs never show such"
        " contacts.",
        apply,
    )


class _Bring(Task):
    domain = "manipulator"
    control_timestep = 0.01
    time_limit = 10.0
    use_peg: ClassVar[bool] = False
    insert: ClassVar[bool] = False
    object: ClassVar[str] = "ball"
    target: ClassVar[str] = "target_ball"

    def load_spec(self) -> mujoco.MjSpec:
        from dm_control.suite import manipulator

        xml, assets = manipulator.make_model(self.use_peg, self.insert)
        return mujoco.MjSpec.from_string(xml.decode() if isinstance(xml, bytes) else xml, assets)

    @functools.cached_property
    def _ids(self) -> dict[str, Any]:
        m = self.mj_model
        arm = [m.joint(j) for j in _ARM_JOINTS]
        limited = np.array([bool(m.jnt_limited[j.id]) for j in arm])
        ranges = np.array([m.jnt_range[j.id] for j in arm])
        obj = [m.joint(f"{self.object}_{axis}") for axis in "xzy"]
        return {
            "arm_qpos": np.array([j.qposadr[0] for j in arm]),
            "arm_dof": np.array([j.dofadr[0] for j in arm]),
            "arm_lo": np.where(limited, ranges[:, 0], -np.pi).astype(np.float32),
            "arm_hi": np.where(limited, ranges[:, 1], np.pi).astype(np.float32),
            "finger": int(m.joint("finger").qposadr[0]),
            "thumb": int(m.joint("thumb").qposadr[0]),
            "object_qpos": np.array([j.qposadr[0] for j in obj]),
            "object_dof": np.array([j.dofadr[0] for j in obj]),
            "object_x_dof": int(obj[0].dofadr[0]),
            "touch": np.array([m.sensor_adr[m.sensor(s).id] for s in _TOUCH_SENSORS]),
            "hand": m.body("hand").id,
            "object": m.body(self.object).id,
            "target": m.body(self.target).id,
            "grasp": m.site("grasp").id,
            "object_site": m.site(self.object).id,
        }

    def default_aux(self) -> dict[str, jax.Array]:
        # target_pos, target_quat: the target body's model.body_pos and model.body_quat (dm-control
        # writes them at every reset; the target hangs off the world body).
        m, target = self.mj_model, self._ids["target"]
        return {"target_pos": jnp.asarray(m.body_pos[target], jnp.float32),
                "target_quat": jnp.asarray(m.body_quat[target], jnp.float32)}

    def aux_from_dm_control(self, physics: Any) -> dict[str, jax.Array]:
        model = physics.named.model
        return {"target_pos": jnp.asarray(model.body_pos[self.target], jnp.float32),
                "target_quat": jnp.asarray(model.body_quat[self.target], jnp.float32)}

    def prepare_render_model(self, mj_model: mujoco.MjModel, aux: dict[str, np.ndarray]) -> None:
        mj_model.body_pos[self._ids["target"]] = np.asarray(aux["target_pos"])
        mj_model.body_quat[self._ids["target"]] = np.asarray(aux["target_quat"])

    def initialize_episode(self, key: jax.Array) -> tuple[mjx.Data, dict[str, jax.Array]]:
        """dm-control's ``Bring.initialize_episode``: redraw the arm, the target and the object until
        nothing touches. The object is in the hand (p = 0.1), at the target (0.1) or uniform with a
        random x velocity (0.8); as in dm-control, a velocity drawn by a rejected attempt stays."""
        ids, d0 = self._ids, self._data0
        aux0 = self.default_aux()

        def draw(carry):
            key, qpos, qvel, _ = carry
            key, k_arm, k_tx, k_tz, k_ta, k_type, k_ox, k_oz, k_oa, k_ov = jax.random.split(key, 10)
            qpos = qpos.at[ids["arm_qpos"]].set(
                jax.random.uniform(k_arm, (len(_ARM_JOINTS),), minval=ids["arm_lo"], maxval=ids["arm_hi"]))
            qpos = qpos.at[ids["finger"]].set(qpos[ids["thumb"]])
            target_x = jax.random.uniform(k_tx, (), minval=-0.4, maxval=0.4)
            target_z = jax.random.uniform(k_tz, (), minval=0.1, maxval=0.4)
            target_angle = jax.random.uniform(k_ta, (), minval=-np.pi, maxval=np.pi)
            aux = {
                "target_pos": aux0["target_pos"].at[0].set(target_x).at[2].set(target_z),
                "target_quat": aux0["target_quat"].at[0].set(jnp.cos(target_angle / 2))
                .at[2].set(jnp.sin(target_angle / 2)),
            }
            init_type = jax.random.choice(k_type, 3, p=jnp.array([_P_IN_HAND, _P_IN_TARGET,
                                                                  1 - _P_IN_HAND - _P_IN_TARGET]))
            # in the hand: at the grasp site, turned with it (positions of the arm just drawn)
            kin = mjx.kinematics(self.model, d0.replace(qpos=qpos))
            grasp_pos, grasp_mat = kin.site_xpos[ids["grasp"]], kin.site_xmat[ids["grasp"]]
            in_hand = jnp.stack([grasp_pos[0], grasp_pos[2],
                                 np.pi - jnp.arctan2(grasp_mat[2, 0], grasp_mat[0, 0])])
            in_target = jnp.stack([target_x, target_z, target_angle])
            uniform = jnp.stack([jax.random.uniform(k_ox, (), minval=-0.5, maxval=0.5),
                                 jax.random.uniform(k_oz, (), minval=0.0, maxval=0.7),
                                 jax.random.uniform(k_oa, (), minval=0.0, maxval=2 * np.pi)])
            obj = jnp.stack([in_hand, in_target, uniform])[init_type]
            qpos = qpos.at[ids["object_qpos"]].set(obj)
            qvel = jnp.where(init_type == 2,
                             qvel.at[ids["object_x_dof"]].set(
                                 jax.random.uniform(k_ov, (), minval=-5.0, maxval=5.0)),
                             qvel)
            return key, qpos, qvel, aux

        def penetrating(carry):
            return count_contacts(self.model, d0.replace(qpos=carry[1])) > 0

        _, qpos, qvel, aux = jax.lax.while_loop(
            penetrating, draw, draw((key, self.qpos0, d0.qvel, aux0)))
        return self.data_from(qpos, qvel), aux

    def _pose(self, data: mjx.Data, body: int) -> jax.Array:
        """dm-control's ``body_2d_pose``: x, z, qw, qy."""
        return jnp.stack([data.xpos[body, 0], data.xpos[body, 2], data.xquat[body, 0],
                          data.xquat[body, 2]])

    def get_observation(self, data: mjx.Data, aux: dict[str, jax.Array]) -> Mapping[str, Any]:
        ids = self._ids
        arm = data.qpos[ids["arm_qpos"]]
        return {
            "arm_pos": jnp.stack([jnp.sin(arm), jnp.cos(arm)], -1).ravel(),
            "arm_vel": data.qvel[ids["arm_dof"]],
            "touch": jnp.log1p(data.sensordata[ids["touch"]]),
            "hand_pos": self._pose(data, ids["hand"]),
            "object_pos": self._pose(data, ids["object"]),
            "object_vel": data.qvel[ids["object_dof"]],
            "target_pos": jnp.stack([aux["target_pos"][0], aux["target_pos"][2],
                                     aux["target_quat"][0], aux["target_quat"][2]]),
        }

    def get_reward(self, data: mjx.Data, aux: dict[str, jax.Array]) -> jax.Array:
        # The target's site sits at its body's origin.
        distance = jnp.linalg.norm(aux["target_pos"] - data.site_xpos[self._ids["object_site"]])
        return rewards.tolerance(distance, (0, _CLOSE), _CLOSE * 2)


class BringBall(_Bring):
    task = "bring_ball"
    model_edits: ClassVar[tuple[ModelEdit, ...]] = (_contacts(), solver_iterations(10, 10))
    divergence_tolerance = 3e-4  # measured 8.6e-5 (the suite's build), 1.4e-4 (the library's)
