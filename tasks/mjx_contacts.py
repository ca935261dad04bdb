"""MuJoCo's contact geometry on MJX where MJX's own differs (installed by `stmax_mjx.runtime.setup`).

- Capsule-plane frame. MuJoCo takes the first tangent of a capsule-plane contact from the capsule's
  axis: its component orthogonal to the plane normal, normalised (``mjc_PlaneCapsule`` sets the
  axis, ``mju_makeFrame`` orthogonalises it), for every orientation but exactly along the normal.
  MJX's ``plane_capsule`` falls back to a fixed world axis whenever that component is shorter than
  0.5, i.e. for every capsule within 30 degrees of the normal. With pyramidal friction cones
  (dm-control's default) the friction pyramid then stands at another angle about the normal, which
  changes the contact force (humanoid, whose limbs touch the floor at every angle as it falls:
  docs/tasks/humanoid.md). In planar models the fallback axis is a 90-degree turn of MuJoCo's
  tangent, which maps the 4-edge pyramid onto itself.
- Sphere-capsule point. MuJoCo projects the sphere's centre onto the capsule's axis exactly
  (``mjc_SphereCapsule``). MJX's ``closest_segment_point`` divides by the squared segment length
  plus 1e-6, which moves the point along the axis by a relative 1e-6 / length^2: 1e-3 for
  manipulator's 3.4 cm palm capsules, enough to turn the contact normal and change its force
  (docs/tasks/manipulator.md).

`install` replaces the two MJX collision functions by ones with MuJoCo's geometry (same contact
count and layout) and is idempotent; `replaced` gives MJX's own functions back (for comparisons).
Importing this module changes nothing: `stmax_mjx.runtime.setup` installs it (the entry points call
it; see there).
"""

from __future__ import annotations

import contextlib
import io

import jax
import jax.numpy as jnp

with contextlib.redirect_stdout(io.StringIO()):  # mujoco.mjx prints when the optional warp is absent
    from mujoco.mjx._src import collision_driver, collision_primitive, math
    from mujoco.mjx._src.types import GeomType

_PLANE_CAPSULE = (GeomType.PLANE, GeomType.CAPSULE)
_SPHERE_CAPSULE = (GeomType.SPHERE, GeomType.CAPSULE)
_MIN_NORM = 1e-15  # mju_normalize3's mjMINVAL: below it MuJoCo's tangent becomes (1, 0, 0)
_MJX_OWN: dict = {}  # MJX's functions that `install` replaced, by geom-type pair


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


@collision_primitive.collider(ncon=1)
def sphere_capsule(sphere: collision_primitive.GeomInfo, cap: collision_primitive.GeomInfo):
    """One contact between a sphere and a capsule, at MuJoCo's closest point on the axis."""
    axis = cap.mat[:, 2]
    along = jnp.clip(jnp.dot(sphere.pos - cap.pos, axis), -cap.size[1], cap.size[1])
    dist, pos, n = collision_primitive._sphere_sphere(sphere.pos, sphere.size[0],
                                                      cap.pos + axis * along, cap.size[0])
    return dist, pos, math.make_frame(n)


def install() -> None:
    """Use `plane_capsule` and `sphere_capsule` for every MJX collision traced from now on
    (idempotent)."""
    table = collision_driver._COLLISION_FUNC
    for pair, fn in ((_PLANE_CAPSULE, plane_capsule), (_SPHERE_CAPSULE, sphere_capsule)):
        if table.get(pair) is not fn:
            _MJX_OWN[pair] = table.get(pair)
            table[pair] = fn


def installed() -> bool:
    """Whether `install` has put MuJoCo's geometry in place."""
    table = collision_driver._COLLISION_FUNC
    return table.get(_PLANE_CAPSULE) is plane_capsule and table.get(_SPHERE_CAPSULE) is sphere_capsule


def replaced() -> dict:
    """``{geom-type pair: MJX's own collision function}`` of the pairs that `install` replaces."""
    if _MJX_OWN:
        return dict(_MJX_OWN)
    return {pair: collision_driver._COLLISION_FUNC[pair] for pair in (_PLANE_CAPSULE, _SPHERE_CAPSULE)}
