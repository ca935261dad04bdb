"""MuJoCo's contact frame for capsule-plane contacts on MJX (installed when `tasks` is imported).

MuJoCo takes the first tangent of a capsule-plane contact from the capsule's axis: its component
orthogonal to the plane normal, normalised (``mjc_PlaneCapsule`` sets the axis, ``mju_makeFrame``
orthogonalises it), for every orientation but exactly along the normal. MJX's ``plane_capsule``
falls back to a fixed world axis whenever that orthogonal component is shorter than 0.5, i.e. for
every capsule within 30 degrees of the normal. With pyramidal friction cones (dm-control's default)
the friction pyramid then stands at a different angle about the normal, which changes the contact
force (humanoid, whose limbs touch the floor at every angle as it falls: docs/tasks/humanoid.md).
Planar models are not affected: there the fallback axis is a 90-degree turn of MuJoCo's tangent,
which maps the 4-edge pyramid onto itself.

`install` replaces MJX's plane-capsule collision function by one that builds MuJoCo's frame
(same distances and positions) and is idempotent.
"""

from __future__ import annotations

import contextlib
import io

import jax
import jax.numpy as jnp

with contextlib.redirect_stdout(io.StringIO()):  # mujoco.mjx prints when the optional warp is absent
    from mujoco.mjx._src import collision_driver, collision_primitive
    from mujoco.mjx._src.types import GeomType

_KEY = (GeomType.PLANE, GeomType.CAPSULE)
_MIN_NORM = 1e-15  # mju_normalize3's mjMINVAL: below it MuJoCo's tangent becomes (1, 0, 0)


@collision_primitive.collider(ncon=2)
def plane_capsule(plane: collision_primitive.GeomInfo, cap: collision_primitive.GeomInfo):
    """Two contacts between a plane and a capsule's end spheres, in MuJoCo's contact frame."""
    n, axis = plane.mat[:, 2], cap.mat[:, 2]
    tangent = axis - n * jnp.dot(n, axis)
    norm = jnp.linalg.norm(tangent)
    tangent = jnp.where(norm < _MIN_NORM, jnp.array([1.0, 0.0, 0.0]),
                        tangent / jnp.maximum(norm, _MIN_NORM))
    frame = jnp.array([[n, tangent, jnp.cross(n, tangent)]])
    segment = axis * cap.size[1]
    collisions = []
    for offset in (segment, -segment):
        dist, pos = collision_primitive._plane_sphere(n, plane.pos, cap.pos + offset, cap.size[0])
        collisions.append((dist[None], pos[None], frame))
    return jax.tree_util.tree_map(lambda *x: jnp.concatenate(x), *collisions)


def install() -> None:
    """Use `plane_capsule` for every MJX capsule-plane collision traced from now on."""
    collision_driver._COLLISION_FUNC[_KEY] = plane_capsule


def mjx_plane_capsule():
    """MJX's own function (for tests comparing the two)."""
    return collision_primitive.plane_capsule
