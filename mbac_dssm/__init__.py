"""mbac_dssm: model-based actor-critic with transferable deep state-space models, on TorchRL.

Sub-packages, in the order data flows through them:

* :mod:`mbac_dssm.envs` -- the four partially observed DMC tasks as TorchRL (and Gymnasium) envs;
* :mod:`mbac_dssm.data` -- random-action sequence datasets on disk, TorchRL slice sampling;
* :mod:`mbac_dssm.modules` -- the multi-level fusion DVBF world model and the agent networks;
* :mod:`mbac_dssm.objectives` -- ELBO, REWO, curriculum (Bayesian update) and actor-critic losses;
* :mod:`mbac_dssm.agents` -- training loops (sequence model, model-based actor-critic);
* :mod:`mbac_dssm.evaluation` -- MSE-30, linear probes, plots and videos.
"""
import os

# Headless MuJoCo rendering: EGL works on CPU-only machines (Mesa) and on GPUs. Set before any
# MuJoCo import so that the backend is chosen once; a user's own MUJOCO_GL always wins.
os.environ.setdefault("MUJOCO_GL", "egl")

try:  # MuJoCo picks its GL backend at import (and TorchRL imports MuJoCo): fail early, clearly.
    import mujoco  # noqa: F401
except Exception as _error:  # noqa: BLE001 -- a bad backend raises RuntimeError or AttributeError
    raise ImportError(
        f"MuJoCo could not load with MUJOCO_GL={os.environ['MUJOCO_GL']!r} ({_error}). Set "
        f"MUJOCO_GL=egl for headless rendering (Mesa's CPU driver or an NVIDIA GPU), or "
        f"MUJOCO_GL=glfw with a display.") from _error

__version__ = "0.1.0"
