"""Per-task defaults of sequence-model training: the thesis' tables (``full``) and CPU-sized runs.

``full`` follows Tables B.1 (cart-pole) and B.2 (pixel pendulum) of the thesis; the state pendulum
has no table there and uses cart-pole's settings with longer windows. ``cpu`` keeps the method
and shrinks batch, windows, data and (for pixels) the conv channels so that a run finishes in
minutes on two cores. Any field can be overridden from the command line.

Units: ``zeta_rec`` is a threshold on the reconstruction NLL in nats per time step under
``p(x | y) = N(x; decoder(y), obs_scale² I)`` summed over the observation's entries
(docs/method.md). For frames ``obs_scale = 1/sqrt(2π)`` so the NLL is exactly ``π · SSE`` with
the SSE over the frame's 3·H·W entries in [0, 1].
"""
from __future__ import annotations

import math

PIXEL_OBS_SCALE = 1.0 / math.sqrt(2.0 * math.pi)
PRESETS: tuple[str, ...] = ("cpu", "full")

_STATE_PENDULUM = dict(d_y=8, d_z=4, obs_scale=0.1, zeta_rec=-2.5, lambda_rec_init=10.0,
                       nu_rec=1.0, lambda_bu_init=5.0, nu_bu=100.0, zeta_bu=0.001)
_CARTPOLE = dict(d_y=8, d_z=4, obs_scale=0.1, zeta_rec=-2.0, lambda_rec_init=10.0, nu_rec=1.0,
                 lambda_bu_init=5.0, nu_bu=100.0, zeta_bu=0.001)
_PIXELS = dict(d_y=8, d_z=4, obs_scale=PIXEL_OBS_SCALE, lambda_rec_init=100.0, nu_rec=1.0,
               lambda_bu_init=4.0, nu_bu=100.0, zeta_bu=0.3)

SEQUENCE_MODEL_PRESETS: dict[tuple[str, str], dict] = {
    ("pendulum-state", "full"): dict(_STATE_PENDULUM, batch_size=512, seq_len=32, episodes=3000,
                                     steps=100),
    ("pendulum-state", "cpu"): dict(_STATE_PENDULUM, batch_size=64, seq_len=32, episodes=1000,
                                    steps=100),
    ("cartpole-state", "full"): dict(_CARTPOLE, batch_size=512, seq_len=8, episodes=1000,
                                     steps=100),
    ("cartpole-state", "cpu"): dict(_CARTPOLE, batch_size=128, seq_len=16, episodes=1000,
                                    steps=100),
    ("pendulum-pixels", "full"): dict(_PIXELS, zeta_rec=3.0, batch_size=128, seq_len=40,
                                      episodes=1000, steps=100, conv_channels=(32, 64, 128)),
    ("pendulum-pixels", "cpu"): dict(_PIXELS, zeta_rec=10.0, batch_size=16, seq_len=32,
                                     episodes=400, steps=100, conv_channels=(16, 32, 64)),
}
SEQUENCE_MODEL_PRESETS[("pendulum-pixels-heavy", "full")] = SEQUENCE_MODEL_PRESETS[
    ("pendulum-pixels", "full")]
SEQUENCE_MODEL_PRESETS[("pendulum-pixels-heavy", "cpu")] = SEQUENCE_MODEL_PRESETS[
    ("pendulum-pixels", "cpu")]


def default_preset(device: str) -> str:
    """``full`` on a GPU, ``cpu`` otherwise."""
    return "full" if str(device).startswith("cuda") else "cpu"


def _lookup(table: dict, env: str, preset: str, what: str) -> dict:
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; choose one of {list(PRESETS)}")
    try:
        return dict(table[(env, preset)])
    except KeyError:
        raise ValueError(f"no {what} preset for env {env!r}") from None


def sequence_model_preset(env: str, preset: str) -> dict:
    """The sequence-model defaults for ``env`` under ``preset``."""
    return _lookup(SEQUENCE_MODEL_PRESETS, env, preset, "sequence-model")


# -- model-based actor-critic (Table B.3) --------------------------------------------------------
# Warm-up data: §5.2 says 50 random trajectories of 200 steps (10,000 decisions), Table B.3 says
# 4,000 steps; we take §5.2's figure. The swing-up reward is sparse (1 within 8° of upright): in
# random data about 0.3 % of the decisions are rewarded, and with 4,000 decisions the reward
# model saw 3 of them (runs/old-mbac-state-a).
_MBAC_FULL = dict(d_y=32, d_z=8, conv_channels=(32, 64, 128), batch_size=128, seq_len=32,
                  traj_len=200, collect_every=200, init_steps=10_000, warmup_updates=40_000,
                  env_steps=500_000, eval_every=20_000)
MBAC_PRESETS: dict[tuple[str, str], dict] = {
    ("pendulum-pixels", "full"): _MBAC_FULL,
    ("pendulum-pixels", "cpu"): dict(d_y=16, d_z=6, conv_channels=(16, 32, 64), batch_size=16,
                                     seq_len=32, traj_len=100, collect_every=100,
                                     init_steps=10_000, warmup_updates=1500, env_steps=60_000,
                                     eval_every=8000, imagine_starts=256, minutes=20.0),
    ("pendulum-state", "full"): dict(d_y=8, d_z=4, batch_size=128, seq_len=32, traj_len=200,
                                     collect_every=200, init_steps=10_000, warmup_updates=10_000,
                                     env_steps=100_000, eval_every=10_000),
    ("pendulum-state", "cpu"): dict(d_y=8, d_z=4, batch_size=64, seq_len=32, traj_len=200,
                                    collect_every=100, init_steps=10_000, warmup_updates=3000,
                                    env_steps=100_000, eval_every=10_000, imagine_starts=256),
}
MBAC_PRESETS[("pendulum-pixels-heavy", "full")] = MBAC_PRESETS[("pendulum-pixels", "full")]
MBAC_PRESETS[("pendulum-pixels-heavy", "cpu")] = MBAC_PRESETS[("pendulum-pixels", "cpu")]


def mbac_preset(env: str, preset: str) -> dict:
    """The MBAC loop's defaults for ``env`` under ``preset`` (on top of the sequence model's)."""
    return _lookup(MBAC_PRESETS, env, preset, "MBAC")
