"""MuJoCo's own contact geometry for three primitive pairs in MJX's JAX collision (``install``).

MJX 3.17 departs from MuJoCo (``engine_collision_primitive.c``) on three pairs the DMC models use:

- plane–capsule: MuJoCo frames both contacts with (normal, the capsule axis projected onto the plane, their
  cross product) whatever the axis's tilt (only an axis exactly along the normal falls back to (1, 0, 0));
  MJX does so only where that projection is at least 0.5 long, i.e. the axis more than 30° from the normal,
  and gives a steeper capsule (a foot landing on its toe or heel, a shin upright on the floor) the normal's
  default frame. With condim 3 and the pyramidal cone that dm_control's models use, the friction pyramid
  turns with the frame (the friction bound in a direction changes by up to √2), so the constraint solution
  differs, not only its coordinates: 150 of 3500 humanoid plane–capsule contacts visited under random
  actions had the other frame, and in 10 of 200 visited humanoid states one control step ended with joint
  velocities up to 35% of the observation's scale apart (one: dm_control 1.20, MJX 0.44).
- sphere–capsule and capsule–capsule: MJX regularises the closest-point projections (``+ 1e-6`` in the
  denominators), which moves the contact point along short segments and tilts the normal by up to 1.2e-4
  rad on visited humanoid states; MuJoCo projects exactly. A condim-1 contact depends on its normal, so the
  next state moved by ~1e-4 relative even in float64.

The replacements below keep MJX's shapes (one contact for sphere–capsule and capsule–capsule, two for
plane–capsule) and its sphere–sphere helper, and compute MuJoCo's closest points and frames. One case is
left as MJX has it: two capsules whose axes are parallel to within ``mjMINVAL`` get MuJoCo's first contact
only (MuJoCo may add a second; MJX has room for one per pair).

What this does not change: the other pairs, whose geometry already agrees with MuJoCo on visited states
(``jax_env/tests/test_contact_parity.py``), and MuJoCo Warp (``impl="warp"``), whose compiled plane–capsule
kernel keeps MJX's 0.5 threshold (its sphere–capsule and capsule–capsule project as MuJoCo does;
``docs/environments.md``).

The functions go into MJX's table of collision functions, which MJX reads when it traces a collision, so
they apply to every MJX program traced after ``install`` in this process; ``jax_env.base`` installs them
on import. They are written against the pinned mujoco-mjx (``jax_env/requirements.txt``): ``install``
checks that the table still holds MJX's own functions and raises otherwise rather than replace others.
"""

from __future__ import annotations

import jax
from jax import numpy as jp
from mujoco.mjx._src import collision_driver, collision_primitive, math
from mujoco.mjx._src.types import GeomType

#: MuJoCo's mjMINVAL: below it ``mju_normalize3`` gives (1, 0, 0) and capsule axes count as parallel
_MINVAL = 1e-15


@collision_primitive.collider(ncon=2)
def plane_capsule(plane, cap):
    """The contacts of a capsule's two end spheres with a plane, framed by (normal, projected axis, their
    cross product) as ``mjc_PlaneCapsule`` and ``mju_makeFrame`` frame them."""
    n, axis = plane.mat[:, 2], cap.mat[:, 2]
    b, b_norm = math.normalize_with_norm(axis - n * jp.dot(n, axis))
    b = jp.where(b_norm < _MINVAL, jp.array([1.0, 0.0, 0.0], dtype=b.dtype), b)
    frame = jp.array([[n, b, jp.cross(n, b)]])
    segment = axis * cap.size[1]
    collisions = []
    for offset in (segment, -segment):
        dist, pos = collision_primitive._plane_sphere(n, plane.pos, cap.pos + offset, cap.size[0])
        collisions.append((dist[None], pos[None], frame))
    return jax.tree_util.tree_map(lambda *x: jp.concatenate(x), *collisions)


@collision_primitive.collider(ncon=1)
def sphere_capsule(sphere, cap):
    """``mjraw_SphereCapsule``: the sphere centre projected onto the capsule's segment, clipped to it, then
    sphere–sphere."""
    axis, half = cap.mat[:, 2], cap.size[1]
    x = jp.clip(jp.dot(axis, sphere.pos - cap.pos), -half, half)
    dist, pos, n = collision_primitive._sphere_sphere(sphere.pos, sphere.size[0], cap.pos + axis * x, cap.size[0])
    return dist, pos, math.make_frame(n)


@collision_primitive.collider(ncon=1)
def capsule_capsule(cap1, cap2):
    """``mjraw_CapsuleCapsule``: the closest points of the two segments (the lines' closest points, clipped
    first on segment 1, then on segment 2, as MuJoCo clips them), then sphere–sphere."""
    axis1 = cap1.mat[:, 2] * cap1.size[1]  # half-segments
    axis2 = cap2.mat[:, 2] * cap2.size[1]
    dif = cap1.pos - cap2.pos
    ma, mb, mc = jp.dot(axis1, axis1), -jp.dot(axis1, axis2), jp.dot(axis2, axis2)
    u, v = -jp.dot(axis1, dif), jp.dot(axis2, dif)
    det = ma * mc - mb * mb
    general = jp.abs(det) >= _MINVAL
    safe_det = jp.where(general, det, 1.0)
    x1 = (mc * u - mb * v) / safe_det
    x2 = (ma * v - mb * u) / safe_det
    x2 = jp.where(x1 > 1, (v - mb) / mc, jp.where(x1 < -1, (v + mb) / mc, x2))
    x1 = jp.clip(x1, -1.0, 1.0)
    x1 = jp.where(x2 > 1, jp.clip((u - mb) / ma, -1, 1), jp.where(x2 < -1, jp.clip((u + mb) / ma, -1, 1), x1))
    x2 = jp.clip(x2, -1.0, 1.0)
    # parallel axes: MuJoCo's first contact, from segment 1's end x1 = 1
    x1 = jp.where(general, x1, 1.0)
    x2 = jp.where(general, x2, jp.clip((v - mb) / mc, -1, 1))
    dist, pos, n = collision_primitive._sphere_sphere(cap1.pos + axis1 * x1, cap1.size[0], cap2.pos + axis2 * x2, cap2.size[0])
    return dist, pos, math.make_frame(n)


_REPLACED = {
    (GeomType.PLANE, GeomType.CAPSULE): (collision_primitive.plane_capsule, plane_capsule),
    (GeomType.SPHERE, GeomType.CAPSULE): (collision_primitive.sphere_capsule, sphere_capsule),
    (GeomType.CAPSULE, GeomType.CAPSULE): (collision_primitive.capsule_capsule, capsule_capsule),
}


def install() -> None:
    """Put the three functions in MJX's collision table (idempotent)."""
    table = collision_driver._COLLISION_FUNC
    for key, (own, ours) in _REPLACED.items():
        current = table.get(key)
        if current is ours:
            continue
        if current is not own or getattr(current, "ncon", None) != ours.ncon:
            raise RuntimeError(
                f"jax_env.mjx_collision: MJX's {key[0].name.lower()}-{key[1].name.lower()} collision is not the one "
                "this module replaces (mujoco-mjx 3.17.0, jax_env/requirements.txt); check it against MuJoCo's "
                "before installing"
            )
        table[key] = ours


def installed() -> bool:
    """Whether MJX traces these functions for the three pairs now."""
    return all(collision_driver._COLLISION_FUNC.get(key) is ours for key, (_, ours) in _REPLACED.items())


def uninstall() -> None:
    """Give MJX its own functions back (for comparisons against MJX as shipped)."""
    for key, (own, _) in _REPLACED.items():
        collision_driver._COLLISION_FUNC[key] = own
