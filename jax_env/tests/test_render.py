"""Rendering stored physics states for the labelling page: different states give different frames, the
strip is a valid PNG of the expected size, and a disabled GL backend is refused by name."""

import os
import zlib
import struct

import numpy as np
import pytest

from jax_env import render

# MuJoCo picks its GL backend when it is first imported: tests/run.sh sets MUJOCO_GL=osmesa.
needs_gl = pytest.mark.skipif(
    os.environ.get("MUJOCO_GL", "") not in ("osmesa", "egl"), reason="set MUJOCO_GL=osmesa|egl (tests/run.sh does) to render"
)


def _states(task):
    m = render._model(task)
    q0 = np.asarray(m.qpos0, dtype=np.float32)
    a = np.concatenate([q0, np.zeros(m.nv, np.float32)])
    b = a.copy()
    b[2] += 0.8  # walker: rotate the torso (rooty)
    return np.stack([np.stack([a, b])])


def _read_png(path):
    data = open(path, "rb").read()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    w, h = struct.unpack(">II", data[16:24])
    pos, idat = 8, b""
    while pos < len(data):
        (n,) = struct.unpack(">I", data[pos : pos + 4])
        tag = data[pos + 4 : pos + 8]
        if tag == b"IDAT":
            idat += data[pos + 8 : pos + 8 + n]
        pos += 12 + n
    raw = zlib.decompress(idat)
    rows = np.frombuffer(raw, np.uint8).reshape(h, 1 + 3 * w)[:, 1:]
    return rows.reshape(h, w, 3)


@needs_gl
def test_different_states_render_different_frames_into_one_strip(tmp_path):
    path = str(tmp_path / "media" / "strip.png")
    t = render.render_strips("walker_walk", _states("walker_walk"), [path], width=64, height=48)
    assert t == 2
    img = _read_png(path)
    assert img.shape == (48, 128, 3)
    left, right = img[:, :64].astype(int), img[:, 64:].astype(int)
    assert left.std() > 5, "a frame is not blank"
    assert np.abs(left - right).mean() > 1, "a rotated torso changes the picture"


def test_a_disabled_gl_backend_is_refused_by_name(monkeypatch):
    monkeypatch.setenv("MUJOCO_GL", "disable")
    with pytest.raises(RuntimeError, match="MUJOCO_GL=osmesa"):
        render.render_frames("walker_walk", _states("walker_walk"))
