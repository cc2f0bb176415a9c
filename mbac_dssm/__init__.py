"""mbac_dssm: model-based actor-critic with transferable deep state-space models, on TorchRL.

Sub-packages, in the order data flows through them:

* :mod:`mbac_dssm.envs` -- the four partially observed DMC tasks as TorchRL (and Gymnasium) envs;
* :mod:`mbac_dssm.data` -- random-action sequence datasets on disk, TorchRL slice sampling;
* :mod:`mbac_dssm.modules` -- the multi-level fusion DVBF world model and the agent networks;
* :mod:`mbac_dssm.objectives` -- ELBO, REWO, curriculum (Bayesian update) and actor-critic losses;
* :mod:`mbac_dssm.agents` -- training loops (sequence model, model-based actor-critic);
* :mod:`mbac_dssm.evaluation` -- MSE-30, linear probes, plots and videos;
* :mod:`mbac_dssm.diagnostics` -- what a trained run's checkpoint and episodes say
  (``python -m mbac_dssm.diagnostics``).
"""
import os
import sys


def _headless_gl_backend(platform: str, environ) -> str | None:
    """The MuJoCo GL backend to set: ``"egl"`` on Linux without a display, else None.

    None leaves MuJoCo's own choice (GLFW with a display, CGL on macOS, WGL on Windows). A
    ``MUJOCO_GL`` the user set always wins, so the answer is then None too.
    """
    if "MUJOCO_GL" in environ or not platform.startswith("linux"):
        return None
    if environ.get("DISPLAY") or environ.get("WAYLAND_DISPLAY"):
        return None
    return "egl"  # works on CPU-only machines (Mesa) and on NVIDIA GPUs


# Set before any MuJoCo import: MuJoCo chooses its backend once, when it is first imported.
_backend = _headless_gl_backend(sys.platform, os.environ)
if _backend is not None:
    os.environ["MUJOCO_GL"] = _backend

try:  # MuJoCo picks its GL backend at import (and TorchRL imports MuJoCo): fail early, clearly.
    import mujoco  # noqa: F401
except Exception as _error:  # noqa: BLE001 -- a bad backend raises RuntimeError or AttributeError
    raise ImportError(
        f"MuJoCo could not load with MUJOCO_GL={os.environ.get('MUJOCO_GL', '<unset>')!r} "
        f"({_error}). Set MUJOCO_GL=egl for headless rendering (Mesa's CPU driver or an NVIDIA "
        f"GPU), or MUJOCO_GL=glfw with a display.") from _error

__version__ = "0.1.0"
