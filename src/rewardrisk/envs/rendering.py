"""Offscreen pictures of the envs that have them (docs/figures.md, Figures 9-10).

MuJoCo renders through the OpenGL backend named by `MUJOCO_GL`, read once when MuJoCo is
imported, so `headless_gl` chooses it first: the user's choice stands; otherwise EGL where
its library is installed, else OSMesa (Debian: `libegl1`, `libosmesa6`). PyBullet's
TinyRenderer needs no OpenGL at all.
"""

from __future__ import annotations

import ctypes.util
import os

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
