"""Offscreen pictures of the envs that have them (docs/figures.md, Figures 9-10).

MuJoCo renders through the OpenGL backend named by `MUJOCO_GL`, read once when MuJoCo is
imported, so `headless_gl` chooses it first: the user's choice stands; otherwise EGL where
its library is installed, else OSMesa (Debian: `libegl1`, `libosmesa6`). PyBullet's
TinyRenderer needs no OpenGL at all.
"""

from __future__ import annotations

import ctypes.util
import os

import numpy as np

from rewardrisk.errors import RewardRiskError

GL_VARIABLE = "MUJOCO_GL"
BACKENDS = (("egl", "EGL"), ("osmesa", "OSMesa"))  # (MUJOCO_GL, the library it loads), in order of preference


def headless_gl() -> str | None:
    """The GL backend MuJoCo will render with, set in `MUJOCO_GL` if the user has not; None where no
    offscreen library is installed."""
    if os.environ.get(GL_VARIABLE):
        return os.environ[GL_VARIABLE]
    for backend, library in BACKENDS:
        if ctypes.util.find_library(library):
            os.environ[GL_VARIABLE] = backend
            return backend
    return None


def renderer_error(name: str, err: Exception) -> RewardRiskError:
    """What to say when MuJoCo cannot open an offscreen context."""
    backend = os.environ.get(GL_VARIABLE, "unset")
    return RewardRiskError(
        f"{name}: MuJoCo cannot render offscreen here (MUJOCO_GL={backend}: {type(err).__name__}: {err}); "
        "install EGL or OSMesa (Debian: apt-get install libegl1 libosmesa6) and set MUJOCO_GL=egl or osmesa "
        "before MuJoCo is first imported"
    )


def mujoco_frames(model, pictured, width: int, height: int, name: str) -> list[np.ndarray]:
    """Frames [height, width, 3] (uint8) of MuJoCo `model` at each joint position of `pictured` [n, nq],
    by MuJoCo's own renderer: a camera that follows the torso (else the first body) from the side,
    3 m away and slightly above, with the floor in view."""
    headless_gl()
    import mujoco

    data = mujoco.MjData(model)
    try:
        renderer = mujoco.Renderer(model, height, width)
    except Exception as err:  # no offscreen OpenGL context: say how to get one
        raise renderer_error(name, err) from None
    camera = mujoco.MjvCamera()
    camera.type = mujoco.mjtCamera.mjCAMERA_TRACKING
    camera.trackbodyid = max(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "torso"), 1)
    camera.distance, camera.elevation, camera.azimuth = 3.0, -8.0, 90.0
    frames = []
    try:
        for q in np.asarray(pictured, np.float64):
            data.qpos[:] = q
            mujoco.mj_forward(model, data)
            renderer.update_scene(data, camera)
            frames.append(renderer.render().copy())
    finally:
        renderer.close()
    return frames
