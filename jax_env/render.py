"""Frames of stored physics states, for the labelling page (``teacher.kind = "human"`` on a DMC task).

The trainer keeps each queried step's physics state (qpos then qvel of the state the step's action led
to); this module sets a plain MuJoCo model of the task's dm_control domain to each state, renders it with
``mujoco.Renderer`` from the domain's first camera (walker/cheetah: the tracking side view), and writes one
PNG per segment with its frames side by side. The GL backend is MuJoCo's ``MUJOCO_GL``: ``osmesa`` on a
CPU machine (Debian's libosmesa6), ``egl`` on a GPU one; ``disable`` cannot render and says so.

What this module does not do: physics (no stepping; ``mj_forward`` only places the bodies).
"""

from __future__ import annotations

import os
import struct
import zlib

import numpy as np

from jax_env.registry import DM_CONTROL_NAMES

_MODELS: dict = {}


def _model(task: str):
    import mujoco

    from jax_env.base import dm_control_asset

    if task not in _MODELS:
        domain, _ = DM_CONTROL_NAMES[task]
        xml, assets = dm_control_asset(domain)
        _MODELS[task] = mujoco.MjModel.from_xml_string(xml, assets)
    return _MODELS[task]


def write_png(path: str, rgb: np.ndarray) -> None:
    """8-bit RGB ``[h, w, 3]`` as a PNG file (written aside, then moved into place)."""
    rgb = np.ascontiguousarray(rgb, dtype=np.uint8)
    h, w, _ = rgb.shape
    raw = b"".join(b"\x00" + rgb[y].tobytes() for y in range(h))

    def chunk(tag: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)

    png = b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
    png += chunk(b"IDAT", zlib.compress(raw, 6)) + chunk(b"IEND", b"")
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    tmp = path + ".part"
    with open(tmp, "wb") as f:
        f.write(png)
    os.replace(tmp, path)


def render_frames(task: str, states: np.ndarray, width: int = 200, height: int = 150) -> np.ndarray:
    """``states`` ``[n, T, nq + nv]`` -> uint8 frames ``[n, T, height, width, 3]``."""
    gl = os.environ.get("MUJOCO_GL", "").strip().lower()
    if gl in ("disable", "disabled", "off", "false", "0"):
        raise RuntimeError(
            f"rendering {task} segments needs MUJOCO_GL=osmesa (CPU, Debian's libosmesa6) or egl (GPU); it is {gl!r}"
        )
    import mujoco

    model = _model(task)
    states = np.asarray(states, dtype=np.float64)
    nq, nv = model.nq, model.nv
    if states.ndim != 3 or states.shape[2] != nq + nv:
        raise ValueError(f"{task} states must be [n, T, {nq + nv}] (qpos {nq} then qvel {nv}), got {states.shape}")
    data = mujoco.MjData(model)
    out = np.zeros(states.shape[:2] + (height, width, 3), dtype=np.uint8)
    renderer = mujoco.Renderer(model, height, width)
    try:
        for i, seg in enumerate(states):
            for t, s in enumerate(seg):
                data.qpos[:] = s[:nq]
                data.qvel[:] = s[nq:]
                mujoco.mj_forward(model, data)
                renderer.update_scene(data, camera=0)
                out[i, t] = renderer.render()
    finally:
        renderer.close()
    return out


def render_strips(task: str, states, paths, width: int = 200, height: int = 150) -> int:
    """Render ``states`` ``[n, T, nq + nv]`` and write segment i's T frames side by side to ``paths[i]``;
    returns T."""
    frames = render_frames(task, states, width, height)
    if len(paths) != frames.shape[0]:
        raise ValueError(f"{frames.shape[0]} segments but {len(paths)} paths")
    for seg, path in zip(frames, paths):
        write_png(path, np.concatenate(list(seg), axis=1))
    return int(frames.shape[1])
