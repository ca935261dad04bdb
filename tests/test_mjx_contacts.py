"""MJX contacts (with `tasks.mjx_contacts` installed) against MuJoCo's own:

- capsule-plane frames, for capsules at every angle to a tilted plane, including within 30 degrees
  of its normal (where MJX's own function uses another tangent);
- sphere-capsule distance, point and frame, for a 3.4 cm capsule (manipulator's palm) touched by a
  small sphere all along it (where MJX's own closest point is off by ~1e-5 m).
"""

from __future__ import annotations

import jax
import mujoco
import numpy as np

import tasks  # noqa: F401  (tests/conftest.py installs tasks.mjx_contacts: runtime.setup)
from tasks.base import mjx

_PLANE_XML = """
<mujoco>
  <worldbody>
    <geom name="plane" type="plane" size="5 5 .1" zaxis=".3 .4 1"/>
    <body><freejoint/><geom name="capsule" type="capsule" size=".05 .2"/></body>
  </worldbody>
</mujoco>
"""

_SPHERE_XML = """
<mujoco>
  <worldbody>
    <body><joint type="slide" axis="1 0 0"/><joint type="slide" axis="0 1 0"/>
      <joint type="slide" axis="0 0 1"/>
      <geom name="sphere" type="sphere" size=".022"/></body>
    <body pos=".1 .2 .3" euler="20 -35 50">
      <geom name="capsule" type="capsule" fromto="0 0 -.0168 0 0 .0168" size=".011"/></body>
  </worldbody>
</mujoco>
"""


def _mujoco_contacts(m, d, qpos_list):
    """MuJoCo's deepest contact at each qpos: (frame 3x3, pos, dist)."""
    out = []
    for qpos in qpos_list:
        d.qpos[:] = qpos
        mujoco.mj_forward(m, d)
        c = sorted(d.contact[:d.ncon], key=lambda c: c.dist)[0]
        out.append((c.frame.reshape(3, 3).copy(), c.pos.copy(), float(c.dist)))
    return out


def _mjx_contacts(m, qpos_list):
    """MJX's deepest contact at each qpos (one compiled, batched collision pass)."""
    mx = mjx.put_model(m, impl="jax")
    d0 = mjx.make_data(mx)
    collide = jax.jit(jax.vmap(lambda q: mjx.collision(mx, mjx.kinematics(mx, d0.replace(qpos=q)))))
    contact = collide(np.asarray(qpos_list, np.float32))._impl.contact
    rows = np.arange(len(qpos_list)), np.argmin(np.asarray(contact.dist), axis=1)
    return (np.asarray(contact.frame)[rows], np.asarray(contact.pos)[rows],
            np.asarray(contact.dist)[rows])


def test_capsule_plane_frames_match_mujoco():
    m = mujoco.MjModel.from_xml_string(_PLANE_XML)
    d = mujoco.MjData(m)
    normal = np.array([0.3, 0.4, 1.0]) / np.linalg.norm([0.3, 0.4, 1.0])
    rng = np.random.default_rng(0)
    quats = rng.normal(size=(64, 4))
    quats /= np.linalg.norm(quats, axis=1, keepdims=True)
    qpos = [np.concatenate([normal * 0.03, q]) for q in quats]  # an end sphere penetrates the plane
    theirs = _mujoco_contacts(m, d, qpos)
    angles = []
    for q in qpos:
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        axis = d.geom_xmat[1].reshape(3, 3)[:, 2]
        angles.append(np.degrees(np.arccos(abs(axis @ normal))))
    assert (np.array(angles) < 30).sum() >= 8, "too few capsules near the normal to test"
    frames, _, _ = _mjx_contacts(m, qpos)
    np.testing.assert_allclose(frames, np.stack([t[0] for t in theirs]), atol=1e-4)


def test_sphere_capsule_contacts_match_mujoco():
    m = mujoco.MjModel.from_xml_string(_SPHERE_XML)
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    center, axis = d.geom_xpos[1].copy(), d.geom_xmat[1].reshape(3, 3)[:, 2].copy()
    rng = np.random.default_rng(1)
    # sphere centres along the whole capsule (and past its ends), 2-3 mm inside contact range
    along = rng.uniform(-0.03, 0.03, 48)
    away = rng.normal(size=(48, 3))
    away -= np.outer(away @ axis, axis)
    away /= np.linalg.norm(away, axis=1, keepdims=True)
    qpos = center + along[:, None] * axis + away * rng.uniform(0.030, 0.031, (48, 1))
    theirs = _mujoco_contacts(m, d, qpos)
    frames, pos, dist = _mjx_contacts(m, qpos)
    np.testing.assert_allclose(dist, [t[2] for t in theirs], atol=2e-7)
    np.testing.assert_allclose(pos, np.stack([t[1] for t in theirs]), atol=1e-6)
    np.testing.assert_allclose(frames[:, 0], np.stack([t[0][0] for t in theirs]), atol=2e-5)
