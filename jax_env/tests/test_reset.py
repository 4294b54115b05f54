"""Reset distributions: every task's jitted ``reset`` gives finite float32 observations of ``obs_dim``;
the tasks whose dm_control reset searches for a contact-free pose (humanoid's redraw loop, quadruped's
height search) start with no contact, and quadruped starts at the lowest contact-free height of the 1 cm
grid. One jit (of the vmapped reset over a few keys) per task."""

import numpy as np
import pytest

import jax
import jax.numpy as jnp

from jax_env.base import contact_at
from jax_env.quadruped import HEIGHT_STEP
from jax_env.registry import make_task

N_KEYS = 4
CONTACT_FREE = ("humanoid_stand", "quadruped_walk")


# The other tasks' reset shapes are covered by test_batch and test_parity; each jit of a reset costs
# a minute of CI here, so only the contact-searching resets are compiled.
@pytest.mark.parametrize("name", CONTACT_FREE)
def test_reset_observation_and_contacts(name):
    task = make_task(name)
    contact_free = name in CONTACT_FREE
    height_search = name.startswith("quadruped") and contact_free

    def run(key):
        state = task.reset(key)
        out = {"obs": state.obs, "qpos": state.data.qpos, "t": state.t}
        if contact_free:
            # make_data's forward pass ran collision: the state's own candidate contacts
            contact = state.data._impl.contact
            out["clearance"] = jnp.min(contact.dist - contact.includemargin)
        if height_search:
            out["touching_lower"] = contact_at(task.mx, state.data.qpos.at[2].add(-HEIGHT_STEP))
        return out

    keys = jax.random.split(jax.random.PRNGKey(0), N_KEYS)
    out = jax.device_get(jax.jit(jax.vmap(run))(keys))

    assert out["obs"].shape == (N_KEYS, task.obs_dim), out["obs"].shape
    assert out["obs"].dtype == np.float32
    assert np.isfinite(out["obs"]).all()
    assert (out["t"] == 0).all()
    # different keys, different starts
    assert len({tuple(np.round(q, 6)) for q in out["qpos"]}) == N_KEYS
    if contact_free:
        print(f"{name}: min clearance per key {np.round(out['clearance'], 4).tolist()}")
        assert (out["clearance"] >= 0).all(), out["clearance"]
    if height_search:
        print(f"{name}: start heights {np.round(out['qpos'][:, 2], 3).tolist()}")
        assert out["touching_lower"].all(), "the height search stopped above the lowest contact-free height"
    if name == "humanoid_stand":
        m = task.mj_model
        hinge_q = out["qpos"][:, 7:]
        lo, hi = m.jnt_range[1:, 0], m.jnt_range[1:, 1]
        assert ((hinge_q >= lo - 1e-6) & (hinge_q <= hi + 1e-6)).all()
        np.testing.assert_allclose(np.linalg.norm(out["qpos"][:, 3:7], axis=1), 1.0, atol=1e-5)
        assert (out["qpos"][:, 3:7] >= 0).all()  # dm_control's rand(4) quaternion draw
