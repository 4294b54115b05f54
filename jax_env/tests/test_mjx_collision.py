"""``jax_env.mjx_collision`` on hand-made poses: a capsule standing steeply on a plane, a sphere against a
short capsule, two crossing capsules. Each pose is checked against MuJoCo's contact (float64 C); the
steep capsule also against MJX's own function, whose frame differs there (the reason for the
replacement: if a later MJX agrees with MuJoCo, the replacement can go)."""

import numpy as np
import pytest

import jax
import jax.numpy as jnp
import mujoco
from mujoco import mjx

import jax_env.base  # noqa: F401  (installs the replacements)
from jax_env import mjx_collision

# A capsule 20° from the vertical, leaning towards 17° from the x axis, with its lower end sphere 5 mm into
# the floor; a sphere 1 cm into a short capsule off its centre; two capsules crossing at 10°, 1 cm into
# each other (condim 3 everywhere, so frames matter; no gravity: only the poses are used).
XML = """
<mujoco>
  <worldbody>
    <geom name="floor" type="plane" size="5 5 .1" condim="3"/>
    <body name="steep" pos="0 0 {z}" zaxis="{steep_axis}">
      <freejoint/>
      <geom name="steep" type="capsule" size=".05 .2" condim="3"/>
    </body>
    <body name="ball" pos="2 0 1.08">
      <freejoint/>
      <geom name="ball" type="sphere" size=".05" condim="3"/>
    </body>
    <body name="short" pos="2.02 0 1" euler="0 90 0">
      <freejoint/>
      <geom name="short" type="capsule" size=".04 .03" condim="3"/>
    </body>
    <body name="bar1" pos="-2 0 1" euler="0 90 0">
      <freejoint/>
      <geom name="bar1" type="capsule" size=".05 .3" condim="3"/>
    </body>
    <body name="bar2" pos="-1.95 0 1.09" zaxis="{bar2_axis}">
      <freejoint/>
      <geom name="bar2" type="capsule" size=".05 .3" condim="3"/>
    </body>
  </worldbody>
</mujoco>
"""
TILT, LEAN = np.radians(20.0), np.radians(17.0)
STEEP_AXIS = (np.sin(TILT) * np.cos(LEAN), np.sin(TILT) * np.sin(LEAN), np.cos(TILT))
# capsule centre height: the lower end sphere (radius 0.05) 5 mm into the floor
Z = 0.2 * np.cos(TILT) + 0.05 - 0.005
BAR2_AXIS = (np.cos(np.radians(10.0)), np.sin(np.radians(10.0)), 0.0)


def _vec(v) -> str:
    return " ".join(f"{x:.12f}" for x in v)


@pytest.fixture(scope="module")
def model():
    m = mujoco.MjModel.from_xml_string(XML.format(z=Z, steep_axis=_vec(STEEP_AXIS), bar2_axis=_vec(BAR2_AXIS)))
    m.opt.gravity[:] = 0
    return m


def _mujoco_contacts(m):
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    return {tuple(sorted(int(g) for g in c.geom)): c for c in d.contact[: d.ncon]}


def _mjx_contacts(m):
    mx = mjx.put_model(m)

    @jax.jit
    def collide(qpos):
        d = mjx.make_data(mx).replace(qpos=qpos)
        return mjx.collision(mx, mjx.kinematics(mx, d))._impl.contact

    c = collide(jnp.asarray(m.qpos0, jnp.float32))
    out = {}
    for j in np.argsort(np.asarray(c.dist)):  # per pair, the deepest candidate
        if c.dist[j] < c.includemargin[j]:
            out.setdefault(tuple(sorted(int(g) for g in c.geom[j])), (float(c.dist[j]), np.asarray(c.pos[j]), np.asarray(c.frame[j])))
    return out


def test_replacements_are_installed_by_jax_env():
    assert mjx_collision.installed()


def test_every_pair_of_the_poses_gets_mujocos_contact(model):
    want, got = _mujoco_contacts(model), _mjx_contacts(model)
    names = {k: "-".join(mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) for g in k) for k in want}
    assert set(got) == set(want), (sorted(names.values()), sorted(got))
    for pair, c in want.items():
        dist, pos, frame = got[pair]
        # float32 geometry against float64: measured <= 8e-8 everywhere; MJX's own functions are off by
        # 1.5e-6 (sphere point), 2e-6 (capsule points), 3.4e-5 (sphere normal) and 0.96 (steep frame)
        np.testing.assert_allclose(dist, c.dist, atol=5e-7, err_msg=names[pair])
        np.testing.assert_allclose(pos, c.pos, atol=5e-7, err_msg=names[pair])
        np.testing.assert_allclose(frame, c.frame.reshape(3, 3), atol=2e-6, err_msg=names[pair])


def test_mjxs_own_plane_capsule_frames_a_steep_capsule_otherwise(model):
    """The capsule axis projects onto the floor with length sin 20° = 0.34 < 0.5: MJX's own function falls
    back to the normal's default tangent (0, 1, 0), MuJoCo and the replacement use the projected axis, 17°
    from the x axis, a friction pyramid turned by 17° (73° from (0, 1, 0))."""
    steep = tuple(sorted((0, mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "steep"))))
    want = _mujoco_contacts(model)[steep].frame.reshape(3, 3)
    mjx_collision.uninstall()
    try:
        own = _mjx_contacts(model)[steep][2]
    finally:
        mjx_collision.install()
    ours = _mjx_contacts(model)[steep][2]
    np.testing.assert_allclose(ours, want, atol=1e-5)
    np.testing.assert_allclose(own[1], [0.0, 1.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(abs(float(want[1] @ [0.0, 1.0, 0.0])), np.sin(LEAN), atol=1e-6)


def test_install_refuses_a_table_it_was_not_written_for():
    from mujoco.mjx._src import collision_driver
    from mujoco.mjx._src.types import GeomType

    key = (GeomType.SPHERE, GeomType.CAPSULE)
    table = collision_driver._COLLISION_FUNC
    kept = table[key]
    table[key] = collision_driver._COLLISION_FUNC[(GeomType.SPHERE, GeomType.SPHERE)]
    try:
        with pytest.raises(RuntimeError, match="sphere-capsule"):
            mjx_collision.install()
    finally:
        table[key] = kept
    assert mjx_collision.installed()
