"""A clear error when the offscreen GL context cannot start, naming the system packages it needs.

MuJoCo renders offscreen through EGL here (``MUJOCO_GL=egl``). When the system
lacks the EGL / OpenGL libraries (or the EGL device asked for does not exist),
``mujoco`` fails deep inside PyOpenGL or its EGL module with an ``ImportError``,
``OSError`` or ``RuntimeError`` whose text does not say what to install.
:func:`gl_context_error` turns any of them into one :class:`GLContextError` line
that names the Debian/Ubuntu packages; the CLIs report it as a user error
(exit code 2, no traceback).

Examples:
    >>> print(gl_context_error(ImportError("libEGL.so.1: cannot open shared object file"), "egl"))
    cannot start the offscreen EGL context for rendering (ImportError: libEGL.so.1: cannot open shared object file); install the system's EGL and OpenGL libraries (Debian/Ubuntu: apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri) or check MUJOCO_EGL_DEVICE_ID
"""

from __future__ import annotations

from t3vf_rl.validation import UserError

__all__ = ["GLContextError", "SYSTEM_PACKAGES", "gl_context_error"]

#: Debian/Ubuntu packages of offscreen rendering per MuJoCo GL backend (EGL: the loader, Mesa's EGL and
#: its drivers, llvmpipe included, for machines without a GPU driver; an NVIDIA driver brings its own EGL).
SYSTEM_PACKAGES: dict[str, tuple[str, ...]] = {
    "egl": ("libegl1", "libegl-mesa0", "libgl1-mesa-dri"),
    "osmesa": ("libosmesa6",),
    "glfw": ("libglfw3", "libgl1"),
}


class GLContextError(UserError, RuntimeError):
    """The offscreen GL context could not start: system libraries or the device are missing (a user error)."""


def gl_context_error(err: BaseException, backend: str) -> GLContextError:
    """One line naming the backend, the underlying error and the packages to install."""
    backend = (backend or "egl").lower()
    cause = " ".join(str(err).split())[:240] or "no message"
    packages = " ".join(SYSTEM_PACKAGES.get(backend, SYSTEM_PACKAGES["egl"]))
    hint = " or check MUJOCO_EGL_DEVICE_ID" if backend == "egl" else ""
    return GLContextError(f"cannot start the offscreen {backend.upper()} context for rendering "
                          f"({type(err).__name__}: {cause}); install the system's EGL and OpenGL libraries "
                          f"(Debian/Ubuntu: apt-get install {packages}){hint}")
