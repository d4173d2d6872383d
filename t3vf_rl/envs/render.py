"""Offscreen rendering of the tabletop scene: the GL backend choice and the shared-context renderer.

The one place the package sets ``MUJOCO_GL`` (EGL unless the user chose another backend) and
``LP_NUM_THREADS`` (0: Mesa's software rasterizer renders in the calling thread):
mujoco and dm_control pick their GL backend when first imported, so :mod:`t3vf_rl.envs`
imports this module before anything that imports them.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")
# Mesa's software rasterizer (llvmpipe, what EGL is on a machine without a GPU) splits every frame over
# one thread per core by default. For a 64x64 frame the hand-off costs more than it saves, and those
# threads take the core the policy's forward (or another worker) runs on: an 8-env evaluation ran
# 1.26x faster with the rasterizer in the rendering thread (docs/scale.md). Set before Mesa loads (the
# first GL context); a value the user set wins; GPU drivers ignore it.
os.environ.setdefault("LP_NUM_THREADS", "0")

import contextlib  # noqa: E402
import threading  # noqa: E402
from collections.abc import Iterator  # noqa: E402

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from t3vf_rl.envs._gl import gl_context_error  # noqa: E402

__all__ = ["MAX_GL_SIZE", "RendererCache", "SharedContextRenderer", "ensure_gl_backend", "release_gl_context"]


def ensure_gl_backend() -> None:
    """Make ``mujoco.Renderer`` use the backend named by ``MUJOCO_GL`` (EGL by default).

    ``mujoco`` picks its GL backend when first imported; importing
    :mod:`torchrl` (which imports ``mujoco`` for its own envs) before this
    module would lock in GLFW, which fails on a headless machine. Rebinding the
    backend class is enough because ``Renderer`` looks it up at construction.
    """
    gl_context = _gl_context_module()
    wanted = os.environ.get("MUJOCO_GL", "egl").lower()
    if wanted == "egl" and getattr(gl_context, "_MUJOCO_GL", "egl") != "egl":
        os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
        from mujoco.egl import GLContext

        gl_context.GLContext = GLContext


class SharedContextRenderer:
    """Offscreen RGB renderer whose MuJoCo context lives in one GL context shared by the whole process.

    ``mujoco.Renderer`` makes a GL context per renderer, and the first
    ``MjrContext`` of a GL context costs ~0.13 s here (the driver's one-off
    set-up), so 16 envs (two methods of 8) spent ~2.3 s building renderers
    before their first step. Here every renderer of the process makes its
    ``MjrContext`` (textures, offscreen framebuffer) in one shared GL context:
    the first costs the same, every further one ~0.05 s. The draw calls are
    those of ``mujoco.Renderer.render`` (``mjv_updateScene``, ``mjr_render``,
    ``mjr_readPixels``, flipped rows), so images are bit-identical
    (``tests/envs/test_render_shared.py``).

    The shared context is current in one thread at a time: a process-wide
    lock is held from making it current to releasing it after the read, so
    envs of several threads (``--overlap``, thread-backed evaluators) render
    in turn; MuJoCo's render binding holds the GIL anyway.

    Args:
        model: the compiled model.
        height, width: image size (at most the model's offscreen buffer).

    Examples:
        >>> from t3vf_rl.envs import TabletopSim
        >>> sim = TabletopSim()
        >>> r = SharedContextRenderer(sim.model, 64, 64)
        >>> r.update_scene(sim.data, camera=0)
        >>> r.render().shape
        (64, 64, 3)
        >>> r.close()
    """

    _context = None
    _lock = threading.Lock()

    def __init__(self, model: mujoco.MjModel, height: int, width: int, max_geom: int = 10000) -> None:
        if width > model.vis.global_.offwidth or height > model.vis.global_.offheight:
            raise ValueError(f"image {height}x{width} exceeds the model's offscreen buffer "
                             f"{model.vis.global_.offheight}x{model.vis.global_.offwidth}")
        self.model, self.height, self.width = model, int(height), int(width)
        self.scene = mujoco.MjvScene(model=model, maxgeom=max_geom)
        self.option = mujoco.MjvOption()
        self.camera = mujoco.MjvCamera()
        self.rect = mujoco.MjrRect(0, 0, self.width, self.height)
        with self._current():
            self.con = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150.value)
            mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN.value, self.con)

    @classmethod
    @contextlib.contextmanager
    def _current(cls) -> Iterator[None]:
        """Hold the lock with the shared context current in this thread; release both after."""
        with cls._lock:
            try:
                if cls._context is None:
                    ensure_gl_backend()
                    cls._context = _gl_context_module().GLContext(MAX_GL_SIZE, MAX_GL_SIZE)
                cls._context.make_current()
            except Exception as err:  # missing EGL/GL libraries or device: one line naming the packages
                raise gl_context_error(err, os.environ.get("MUJOCO_GL", "egl")) from err
            try:
                yield
            finally:
                release_gl_context()

    def update_scene(self, data: mujoco.MjData, camera: int = -1, model: mujoco.MjModel | None = None) -> None:
        """The scene of ``data`` seen from fixed camera ``camera`` (-1: the free camera).

        ``model``: the model of ``data`` when it is not the one this renderer was made for, but a
        model compiled from the same scene (a :class:`RendererCache` renderer shared by several
        simulations). The ``MjrContext`` holds only what the compile fixed (textures, meshes, the
        materials' texture maps); what an episode edits (camera, lights, material colours, geom
        materials) is read from ``model`` into the scene here.
        """
        model = self.model if model is None else model
        cam = self.camera
        if camera == -1:
            cam.type = mujoco.mjtCamera.mjCAMERA_FREE
            mujoco.mjv_defaultFreeCamera(model, cam)
        else:
            cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
            cam.fixedcamid = int(camera)
        mujoco.mjv_updateScene(model, data, self.option, None, cam, mujoco.mjtCatBit.mjCAT_ALL.value,
                               self.scene)

    def render(self) -> np.ndarray:
        """``[H, W, 3]`` uint8 of the last updated scene."""
        if self.con is None:
            raise RuntimeError("render cannot be called after close")
        buf = np.empty((self.height, self.width, 3), dtype=np.uint8)
        with self._current():
            mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN.value, self.con)
            mujoco.mjr_render(self.rect, self.scene, self.con)
            mujoco.mjr_readPixels(buf, None, self.rect, self.con)
        buf[:] = np.flipud(buf)  # GL rows run bottom-up (as mujoco.Renderer does; numpy buffers the overlap)
        return buf

    def close(self) -> None:
        if getattr(self, "con", None) is not None:
            with self._current():
                self.con.free()
            self.con = None

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # interpreter shutdown: the GL context may be gone first
            pass


class RendererCache:
    """Renderers shared by several simulations, one per compiled scene (``key``), least recently used kept.

    A renderer's ``MjrContext`` holds what the compile of its model fixed (textures, meshes, the
    materials' texture maps, the offscreen buffer), so it draws any model compiled from the same
    scene, given that model at :meth:`SharedContextRenderer.update_scene`. N simulations of one
    batched env then make one renderer per scene structure instead of N (each ~0.05 s and its GPU
    buffers). Models of different scenes (other distractor geoms) need their own.

    Args:
        height, width: image size of the renderers.
        capacity: renderers kept; the least recently used beyond it is closed (a later ``get`` remakes it).

    Examples:
        >>> from t3vf_rl.envs import TabletopSim
        >>> cache = RendererCache(64, 64)
        >>> a, b = TabletopSim(renderers=cache), TabletopSim(renderers=cache)
        >>> a.renderer is b.renderer, len(cache)
        (True, 1)
        >>> cache.close()
    """

    def __init__(self, height: int, width: int, capacity: int = 12) -> None:
        self.height, self.width, self.capacity = int(height), int(width), int(capacity)
        self._renderers: dict = {}  # insertion order = recency (moved to the end on use)
        self.builds = 0

    def __len__(self) -> int:
        return len(self._renderers)

    def get(self, key: object, model: mujoco.MjModel) -> SharedContextRenderer:
        """The renderer of scene ``key``, made from ``model`` (any model of that scene) on first use."""
        r = self._renderers.pop(key, None)
        if r is None:
            r = SharedContextRenderer(model, self.height, self.width)
            self.builds += 1
        self._renderers[key] = r
        if len(self._renderers) > self.capacity:
            old = next(iter(self._renderers))
            self._renderers.pop(old).close()
        return r

    def close(self) -> None:
        for r in self._renderers.values():
            r.close()
        self._renderers.clear()


def _gl_context_module():
    """mujoco's GL-context module: under ``rendering.classic`` from 4.0, at the top in 3.x (beside LIBERO)."""
    try:
        from mujoco.rendering.classic import gl_context
    except ImportError:
        from mujoco import gl_context
    return gl_context


#: Side of the shared GL context's default surface (renders go to each MjrContext's own offscreen buffer).
MAX_GL_SIZE = 64


def release_gl_context() -> None:
    """Unbind the calling thread's current EGL context (no-op for other GL backends).

    ``mujoco.Renderer`` makes its context current at construction and at every
    ``render()`` and leaves it bound to that thread; EGL forbids binding a
    context current in another thread (``EGL_BAD_ACCESS``). Releasing it after
    each render lets an env built in one thread step in another (Ray actors,
    TorchRL's thread-backed evaluators). Costs a few microseconds per frame.
    """
    if os.environ.get("MUJOCO_GL", "egl").lower() != "egl":
        return
    import mujoco.egl as mj_egl

    if mj_egl.EGL_DISPLAY is not None:
        EGL = mj_egl.EGL
        EGL.eglMakeCurrent(
            mj_egl.EGL_DISPLAY, EGL.EGL_NO_SURFACE, EGL.EGL_NO_SURFACE, EGL.EGL_NO_CONTEXT
        )
