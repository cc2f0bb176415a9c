"""Fast offscreen MuJoCo rendering for small frames.

MuJoCo's default offscreen render (what ``dm_control``'s ``physics.render`` and TorchRL's
``DMControlWrapper(from_pixels=True)`` use) costs ~14 ms a frame on a CPU whatever the size:
shadow maps (2048², from DMC's ``visual.xml``), reflections, the skybox and multisampling dominate.
With those four off the pole is still clearly drawn and a 32×32 frame costs ~0.5 ms on Mesa's
CPU driver. ``benchmarks/env_throughput.py`` measures both side by side.
"""
from __future__ import annotations

import os

import numpy as np

_GL_HINT = ("Set MUJOCO_GL=egl for headless rendering (Mesa's CPU driver or an NVIDIA GPU), "
            "or MUJOCO_GL=glfw with a display. Pixel envs need one of them; state envs do not.")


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

        model.vis.quality.offsamples = 0  # no multisampling
        try:
            self._renderer = mujoco.Renderer(model, size, size)
        except Exception as error:  # noqa: BLE001 -- GL errors come in many types
            backend = os.environ.get("MUJOCO_GL", "<unset>")
            context = getattr(mujoco, "GLContext", None)
            used = f"{context.__module__}" if context is not None else "unknown"
            raise RuntimeError(
                f"could not start MuJoCo offscreen rendering (MUJOCO_GL={backend!r}, MuJoCo's GL "
                f"context comes from {used}): {error}. MuJoCo picks its backend when it is first "
                f"imported, so set MUJOCO_GL in the environment or import mbac_dssm before "
                f"torchrl / dm_control / mujoco. {_GL_HINT}") from error
        flags = self._renderer.scene.flags
        for flag in ("mjRND_SHADOW", "mjRND_REFLECTION", "mjRND_SKYBOX"):
            flags[getattr(mujoco.mjtRndFlag, flag)] = 0
        self._camera = mujoco.MjvCamera()
        self._camera.type = mujoco.mjtCamera.mjCAMERA_FREE
        self._camera.lookat[:] = lookat
        self._camera.distance = distance
        self._camera.azimuth = azimuth
        self._camera.elevation = elevation
        self._frame = np.empty((size, size, 3), dtype=np.uint8)
        self.size = size

    def render(self, data) -> np.ndarray:
        """The frame of ``data`` (``mujoco.MjData``) as a new uint8 array ``[3, H, W]``."""
        self._renderer.update_scene(data, camera=self._camera)
        self._renderer.render(out=self._frame)
        return np.ascontiguousarray(self._frame.transpose(2, 0, 1))

    def close(self) -> None:
        self._renderer.close()
