"""Capsule-plane contact frames on MJX (with `tasks.contact_frame` installed) against MuJoCo's own,
for capsules at every angle to a tilted plane, including within 30 degrees of its normal (where
MJX's own function uses another tangent)."""

from __future__ import annotations

import jax
import mujoco
import numpy as np

import tasks  # noqa: F401  (installs tasks.contact_frame)
from tasks.base import mjx

_XML = """
<mujoco>
  <worldbody>
    <geom name="plane" type="plane" size="5 5 .1" zaxis=".3 .4 1"/>
    <body><freejoint/><geom name="capsule" type="capsule" size=".05 .2"/></body>
  </worldbody>
</mujoco>
"""


def test_capsule_plane_frames_match_mujoco():
    m = mujoco.MjModel.from_xml_string(_XML)
    d = mujoco.MjData(m)
    normal = np.array([0.3, 0.4, 1.0]) / np.linalg.norm([0.3, 0.4, 1.0])
    rng = np.random.default_rng(0)
    quats = rng.normal(size=(64, 4))
    quats /= np.linalg.norm(quats, axis=1, keepdims=True)
    qpos, frames, angles = [], [], []
    for quat in quats:
        d.qpos[:3] = normal * 0.03  # an end sphere penetrates the plane at every angle
        d.qpos[3:] = quat
        mujoco.mj_forward(m, d)
        contact = sorted(d.contact[:d.ncon], key=lambda c: c.dist)[0]
        axis = d.geom_xmat[1].reshape(3, 3)[:, 2]
        angles.append(np.degrees(np.arccos(abs(axis @ normal))))
        qpos.append(d.qpos.copy())
        frames.append(contact.frame.reshape(3, 3).copy())
    angles = np.array(angles)
    assert (angles < 30).sum() >= 8, "too few capsules near the normal to test the fallback case"

    mx = mjx.put_model(m, impl="jax")
    d0 = mjx.make_data(mx)
    collide = jax.jit(jax.vmap(lambda q: mjx.collision(mx, mjx.kinematics(mx, d0.replace(qpos=q)))))
    contact = collide(np.asarray(qpos, np.float32))._impl.contact
    deepest = np.argmin(np.asarray(contact.dist), axis=1)
    ours = np.asarray(contact.frame)[np.arange(len(qpos)), deepest]
    np.testing.assert_allclose(ours, np.asarray(frames), atol=1e-4)
