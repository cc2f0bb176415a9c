"""Fast offscreen MuJoCo rendering for small frames.

MuJoCo's default offscreen render (what ``dm_control``'s ``physics.render`` and TorchRL's
``DMControlWrapper(from_pixels=True)`` use) costs ~14 ms a frame on a CPU whatever the size:
shadow maps (2048², from DMC's ``visual.xml``), reflections, the skybox and multisampling dominate.
With those four off the pole is still clearly drawn and a small frame costs a fraction of a
millisecond on Mesa's CPU driver. ``benchmarks/env_throughput.py`` measures both side by side;
the figures live in ``docs/environments.md``.

The frame path, per frame: update the scene from ``MjData``, make our GL context current (several
renderers may share a process), ``mjr_render``, read the pixels back into one preallocated
``[H, W, 3]`` buffer, and flip + transpose it into a new uint8 ``[3, H, W]`` array in a single copy.
It calls MuJoCo's public ``mjv_`` / ``mjr_`` functions directly rather than
``mujoco.Renderer.render``, which copies the scene flags twice and the frame twice per call.
"""
from __future__ import annotations

import os

import numpy as np

_GL_HINT = ("Set MUJOCO_GL=egl for headless rendering (Mesa's CPU driver or an NVIDIA GPU), "
            "or MUJOCO_GL=glfw with a display. Pixel envs need one of them; state envs do not.")

# Mesa's CPU driver (llvmpipe) rasterises in 64x64-pixel tiles on a pool of threads, one per core.
# Our frames (at most 64x64) are a single tile, so extra threads cannot share the work and only add
# a hand-off per frame; rasterising in the calling thread measured faster on two contended cores.
# Mesa reads the variable when the first GL display opens; the user's own value always wins, and
# other drivers (NVIDIA's EGL) ignore it.
_LLVMPIPE_THREADS = "0"


def _small_offscreen_context(mujoco, model, size: int):
    """An ``MjrContext`` whose offscreen framebuffer is ``size`` x ``size``, not the model's.

    The model asks for 640x480 (``visual/global offwidth, offheight``); a frame drawn in its
    corner looks the same, but the driver then clears and keeps in cache a buffer up to 300x
    larger. The model's values are restored at once, so other renderers (``physics.render``)
    still get them.
    """
    width, height = model.vis.global_.offwidth, model.vis.global_.offheight
    model.vis.global_.offwidth = model.vis.global_.offheight = size
    try:
        return mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150)
    finally:
        model.vis.global_.offwidth, model.vis.global_.offheight = width, height


class FastRenderer:
    """Render a MuJoCo model from a free camera with the costly effects switched off.

    Args:
        model: ``mujoco.MjModel``.
        size: frame side in pixels.
        lookat, distance, azimuth, elevation: the free camera (default: side view of the
            pendulum, filling the frame).
    """

    def __init__(self, model, size: int, *, lookat=(0.0, 0.0, 0.6), distance: float = 1.45,
                 azimuth: float = 90.0, elevation: float = 0.0):
        import mujoco

        os.environ.setdefault("LP_NUM_THREADS", _LLVMPIPE_THREADS)
        model.vis.quality.offsamples = 0  # no multisampling
        self._model = model
        self._gl = None
        self._context = None
        try:
            self._gl = mujoco.GLContext(size, size)
            self._gl.make_current()
            self._context = _small_offscreen_context(mujoco, model, size)
        except Exception as error:  # noqa: BLE001 -- GL errors come in many types
            backend = os.environ.get("MUJOCO_GL", "<unset>")
            context = getattr(mujoco, "GLContext", None)
            used = f"{context.__module__}" if context is not None else "unknown"
            raise RuntimeError(
                f"could not start MuJoCo offscreen rendering (MUJOCO_GL={backend!r}, MuJoCo's GL "
                f"context comes from {used}): {error}. MuJoCo picks its backend when it is first "
                f"imported, so set MUJOCO_GL in the environment or import mbac_dssm before "
                f"torchrl / dm_control / mujoco. {_GL_HINT}") from error
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._context)
        self._scene = mujoco.MjvScene(model, maxgeom=10000)  # as mujoco.Renderer
        flags = self._scene.flags
        for flag in ("mjRND_SHADOW", "mjRND_REFLECTION", "mjRND_SKYBOX"):
            flags[getattr(mujoco.mjtRndFlag, flag)] = 0
        self._option = mujoco.MjvOption()
        self._camera = mujoco.MjvCamera()
        self._camera.type = mujoco.mjtCamera.mjCAMERA_FREE
        self._camera.lookat[:] = lookat
        self._camera.distance = distance
        self._camera.azimuth = azimuth
        self._camera.elevation = elevation
        self._rect = mujoco.MjrRect(0, 0, size, size)
        self._hwc = np.empty((size, size, 3), dtype=np.uint8)  # GL's rows: bottom row first
        self._all = mujoco.mjtCatBit.mjCAT_ALL
        self._mujoco = mujoco
        self.size = size

    def render(self, data) -> np.ndarray:
        """The frame of ``data`` (``mujoco.MjData``) as a new uint8 array ``[3, H, W]``."""
        mujoco = self._mujoco
        if self._context is None:
            raise RuntimeError("render called after close")
        mujoco.mjv_updateScene(self._model, data, self._option, None, self._camera, self._all,
                               self._scene)
        self._gl.make_current()
        mujoco.mjr_render(self._rect, self._scene, self._context)
        mujoco.mjr_readPixels(self._hwc, None, self._rect, self._context)
        return np.ascontiguousarray(self._hwc[::-1].transpose(2, 0, 1))

    def close(self) -> None:
        """Free the ``MjrContext`` on its own GL context, then the GL context (idempotent)."""
        if self._context is not None:
            self._gl.make_current()
            self._context.free()
            self._context = None
        if self._gl is not None:
            self._gl.free()
            self._gl = None

    def __del__(self) -> None:
        # Left to the garbage collector, the GL context may go first and the MjrContext's
        # textures and framebuffers are then deleted by id on whatever context is current:
        # another renderer's, whose frames turn blank (measured: a second pixel env rendered a
        # constant frame once the first was dropped without close()). Close in order instead.
        try:
            self.close()
        except Exception:  # noqa: BLE001 -- at interpreter exit the GL library may be gone
            pass
