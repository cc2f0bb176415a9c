"""Presets: complete sets of values for the recipes' configs, per task and machine size.

``full`` follows the thesis' tables (B.1 cart-pole, B.2 pixel pendulum, B.3 MBAC); the state
pendulum has no sequence-model table there and uses cart-pole's settings with longer windows.
``cpu`` keeps the method and shrinks batch, windows, data and (for pixels) the conv channels so
that a run finishes in minutes on two cores; every change is listed in docs/method.md.

A preset is read by the recipes' command lines (:func:`mbac_dssm.cli.parse_config`): its values
become the flags' defaults, so ``--help`` and ``--print-config`` show them for the chosen
``--env`` and ``--preset``. :func:`with_preset` does the same for configs built in Python.

Units: ``zeta_rec`` is a threshold on the reconstruction NLL in nats per time step under
``p(x | y) = N(x; decoder(y), obs_scale² I)`` summed over the observation's entries
(docs/method.md). For frames ``obs_scale = 1/sqrt(2π)`` so the NLL is exactly ``π · SSE`` with
the SSE over the frame's 3·H·W entries in [0, 1].
"""
from __future__ import annotations

import dataclasses
import math
from typing import Any, TypeVar

import torch

from mbac_dssm.modules.networks import resolve_conv_precision, resolve_precision

T = TypeVar("T")

PIXEL_OBS_SCALE = 1.0 / math.sqrt(2.0 * math.pi)
PRESETS: tuple[str, ...] = ("cpu", "full")

# -- sequence models (Algorithm 2; Tables B.1, B.2) ----------------------------------------------
_STATE_PENDULUM = dict(d_y=8, d_z=4, obs_scale=0.1, zeta_rec=-2.5, lambda_rec_init=10.0,
                       nu_rec=1.0, lambda_bu_init=5.0, nu_bu=100.0, zeta_bu=0.001)
_CARTPOLE = dict(d_y=8, d_z=4, obs_scale=0.1, zeta_rec=-2.0, lambda_rec_init=10.0, nu_rec=1.0,
                 lambda_bu_init=5.0, nu_bu=100.0, zeta_bu=0.001)
_PIXELS = dict(d_y=8, d_z=4, obs_scale=PIXEL_OBS_SCALE, lambda_rec_init=100.0, nu_rec=1.0,
               lambda_bu_init=4.0, nu_bu=100.0, zeta_bu=0.3)

# CPU-sized world-model widths (128 where the thesis has 256, 256 for the 512-wide vector encoder
# and decoder), the same in every cpu preset so that a cpu base transfers into any cpu target; on
# pendulum-state they learn as well in the same updates (docs/results.md, "CPU-sized widths keep
# the world model's quality").
_CPU_WM_WIDTHS = dict(vector_hidden=(256, 256), z_hidden=(128, 128), y_dec_hidden=(128, 128),
                      init_hidden=(128, 128))

SEQUENCE_MODEL_PRESETS: dict[tuple[str, str], dict] = {
    ("pendulum-state", "full"): dict(_STATE_PENDULUM, batch_size=512, seq_len=32, episodes=3000,
                                     steps=100),
    ("pendulum-state", "cpu"): dict(_STATE_PENDULUM, **_CPU_WM_WIDTHS, batch_size=64, seq_len=32,
                                    episodes=1000, steps=100),
    ("cartpole-state", "full"): dict(_CARTPOLE, batch_size=512, seq_len=8, episodes=1000,
                                     steps=100),
    ("cartpole-state", "cpu"): dict(_CARTPOLE, **_CPU_WM_WIDTHS, batch_size=128, seq_len=16,
                                    episodes=1000, steps=100),
    ("pendulum-pixels", "full"): dict(_PIXELS, zeta_rec=3.0, batch_size=128, seq_len=40,
                                      episodes=1000, steps=100, conv_channels=(32, 64, 128)),
    ("pendulum-pixels", "cpu"): dict(_PIXELS, **_CPU_WM_WIDTHS, zeta_rec=10.0, batch_size=16,
                                     seq_len=32, episodes=400, steps=100,
                                     conv_channels=(16, 32, 64)),
    # the pixel pendulum's settings (no thesis table for cart-pole pixels; not yet tuned)
    ("cartpole-pixels", "full"): dict(_PIXELS, zeta_rec=3.0, batch_size=128, seq_len=40,
                                      episodes=1000, steps=100, conv_channels=(32, 64, 128)),
    ("cartpole-pixels", "cpu"): dict(_PIXELS, **_CPU_WM_WIDTHS, zeta_rec=10.0, batch_size=16,
                                     seq_len=32, episodes=400, steps=100,
                                     conv_channels=(16, 32, 64)),
}
SEQUENCE_MODEL_PRESETS[("pendulum-pixels-heavy", "full")] = SEQUENCE_MODEL_PRESETS[
    ("pendulum-pixels", "full")]
SEQUENCE_MODEL_PRESETS[("pendulum-pixels-heavy", "cpu")] = SEQUENCE_MODEL_PRESETS[
    ("pendulum-pixels", "cpu")]

# -- model-based actor-critic (Algorithm 1; Table B.3) -------------------------------------------
# Warm-up data: §5.2 says 50 random trajectories of 200 steps (10,000 decisions), Table B.3 says
# 4,000 steps; the full preset takes §5.2's figure. The swing-up reward is sparse (1 within 8° of
# upright): in random data about 0.3 % of the decisions are rewarded.
# d_y and d_z are equal on the state and pixel tasks of one preset, so that a state agent's ψ
# transfers to the pixel agents (the main job's curriculum).
_MBAC_FULL = dict(d_y=32, d_z=8, conv_channels=(32, 64, 128), batch_size=128, seq_len=32,
                  traj_len=200, collect_every=200, init_steps=10_000, warmup_updates=40_000,
                  env_steps=500_000, eval_every=20_000, imagine_starts=0)
# The cpu presets (docs/method.md, "cpu presets", with the measurements behind each change):
# CPU-sized widths (128 where the thesis has 256, 256 for the 512-wide state encoder / decoder;
# the same ψ widths on state and pixels so that ψ transfers), 100-decision trajectories with one
# update per collected decision, 2,500 random warm-up decisions, DreamerV3's return
# normalisation and bootstrap values clamped into the possible range.
_MBAC_CPU = dict(_CPU_WM_WIDTHS, reward_hidden=(128, 128), critic_hidden=(128, 128), d_y=16,
                 d_z=6, seq_len=32, traj_len=100, collect_every=100, init_steps=2500,
                 imagine_starts=256, return_norm=True, value_bound=True)
# The agent's learning flags of docs/results.md ("What moved the state agent from 139 to 800"), on
# state and pixels alike: the advantage form with a bounded location, training trajectories from
# random states and twice the collection noise (the motor's effect stays in closed-loop data).
_CPU_AGENT = dict(actor_objective="advantage", actor_loc_bound=5.0, collect_reset="random",
                  expl_noise=0.6)
MBAC_PRESETS: dict[tuple[str, str], dict] = {
    ("pendulum-pixels", "full"): _MBAC_FULL,
    ("pendulum-pixels", "cpu"): dict(_MBAC_CPU, **_CPU_AGENT, conv_channels=(16, 32, 64),
                                     batch_size=16,
                                     warmup_updates=1500, env_steps=100_000, eval_every=8000),
    ("pendulum-state", "full"): dict(d_y=32, d_z=8, batch_size=128, seq_len=32, traj_len=200,
                                     collect_every=200, init_steps=10_000, warmup_updates=10_000,
                                     env_steps=100_000, eval_every=10_000, imagine_starts=0),
    # σ_x = 0.05 (a filter precise to ~1° at the top; ζ_rec keeps the initial phase's switch at
    # the same error) and the agent's learning flags
    # one update per two collected decisions (the balance comes at about the same env steps
    # as with one per decision, in half the updates), the actor-critic step beside the world
    # model's on the second core, and evaluations every 4k env steps (a stop at --stop-return
    # comes within 1k updates of the balance), and a quarter of the imagination starts drawn in
    # proportion to the replayed reward (the balance in fewer updates)
    # and an angle encoder / decoder of 128 (the vector widths are the state task's own, not
    # ψ: the transfer is unchanged; the world-model step, the overlapped update's slower half,
    # then costs about what the actor-critic step does)
    ("pendulum-state", "cpu"): dict(_MBAC_CPU, **_CPU_AGENT, batch_size=64, warmup_updates=1000,
                                    env_steps=100_000, eval_every=4000, collect_every=50,
                                    overlap_actor_critic=True, obs_scale=0.05, zeta_rec=-3.08,
                                    imagine_reward_share=0.25, vector_hidden=(128, 128)),
}
MBAC_PRESETS[("pendulum-pixels-heavy", "full")] = MBAC_PRESETS[("pendulum-pixels", "full")]
MBAC_PRESETS[("pendulum-pixels-heavy", "cpu")] = MBAC_PRESETS[("pendulum-pixels", "cpu")]
# The cart-pole: the pendulum's loop and agent (no thesis table), at the action repeat of the
# published 100k-env-step tables (8: one decision every 0.08 s, as the pendulum's 4), with 1,250
# random warm-up decisions (10k env steps, as the pendulum's 2,500 at 4). State: σ_x 0.05 as the
# pendulum's, ζ_rec at the same error per entry over three entries (SSE / σ_x² ≤ 3.2).
# The cart-pole's agent (docs/results.md, "The cart-pole"): d_z 8 and a 256-wide transition (the
# pole's velocity at the top, which the 6 / 128 model folds into the angle), ten times the
# actor's rate and twice its horizon (H 30: 2.4 s), one update per collected decision at its
# action repeat of 8 (the pendulum state agent's updates per env step), and imagined latents held
# within half a span of the starts' box (that transition can diverge off its data at the end of
# the warm-up: 10¹² within 30 steps, a non-finite critic gradient at the first actor-critic step).
# The state preset makes two updates per collected decision (collect_every 200): faster to the
# catch and higher at 100k env steps on three seeds (docs/results.md, "The cart-pole").
# The pixel preset shares d_z and the transition's widths, so that a cart-pole state base's ψ fits.
_CARTPOLE_LOOP = dict(action_repeat=8, init_steps=1250)
_CARTPOLE_AGENT = dict(d_z=8, transition_hidden=(256, 256), lr_actor=1e-3, horizon=30,
                       imagine_support=0.5, collect_every=100)
MBAC_PRESETS[("cartpole-state", "full")] = dict(MBAC_PRESETS[("pendulum-state", "full")],
                                                action_repeat=8)
MBAC_PRESETS[("cartpole-state", "cpu")] = dict(MBAC_PRESETS[("pendulum-state", "cpu")],
                                               **_CARTPOLE_LOOP,
                                               **dict(_CARTPOLE_AGENT, collect_every=200),
                                               zeta_rec=-4.62,
                                               vector_hidden=_CPU_WM_WIDTHS["vector_hidden"])
MBAC_PRESETS[("cartpole-pixels", "full")] = dict(_MBAC_FULL, action_repeat=8)
MBAC_PRESETS[("cartpole-pixels", "cpu")] = dict(MBAC_PRESETS[("pendulum-pixels", "cpu")],
                                                **_CARTPOLE_LOOP, **_CARTPOLE_AGENT)


def default_device() -> str:
    """``cuda`` when a GPU is visible, else ``cpu``."""
    return "cuda" if torch.cuda.is_available() else "cpu"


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
    """The sequence-model values for ``env`` under ``preset``."""
    return _lookup(SEQUENCE_MODEL_PRESETS, env, preset, "sequence-model")


def mbac_preset(env: str, preset: str) -> dict:
    """The MBAC values for ``env`` under ``preset`` (the sequence model's, then the loop's)."""
    values = sequence_model_preset(env, preset)
    values.pop("episodes"), values.pop("steps")
    return {**values, **_lookup(MBAC_PRESETS, env, preset, "MBAC")}


def _machine(partial) -> dict[str, Any]:
    """``device``, ``preset`` and the precisions with ``"auto"`` resolved for this machine."""
    device = default_device() if partial.device == "auto" else partial.device
    preset = default_preset(device) if partial.preset == "auto" else partial.preset
    return dict(device=device, preset=preset,
                conv_precision=resolve_conv_precision(partial.conv_precision, device),
                mlp_precision=resolve_precision(partial.mlp_precision, device))


def resolve_machine(cfg: T) -> T:
    """``cfg`` with ``"auto"`` device, preset and conv precision resolved for this machine (the
    other fields untouched)."""
    return dataclasses.replace(cfg, **_machine(cfg))


def sequence_model_defaults(partial) -> dict[str, Any]:
    """Defaults of the sequence-model recipe for the env / preset / device ``partial`` chose."""
    machine = _machine(partial)
    return {**sequence_model_preset(partial.env, machine["preset"]), **machine}


def mbac_defaults(partial) -> dict[str, Any]:
    """Defaults of the MBAC recipes for the env / preset / device ``partial`` chose."""
    machine = _machine(partial)
    return {**mbac_preset(partial.env, machine["preset"]), **machine}


def with_preset(cls: type[T], defaults_for, **values) -> T:
    """A ``cls`` config with the preset's values, then ``values`` (what the command line does for
    the flags it was given)."""
    partial = cls(**values)
    preset = {k: v for k, v in defaults_for(partial).items() if k not in values
              or values[k] == "auto"}
    return dataclasses.replace(partial, **preset)
