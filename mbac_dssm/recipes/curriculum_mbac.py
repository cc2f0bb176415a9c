"""The thesis' curriculum end to end (§5.2): a state MBAC base, then pixel MBAC from it, on the
pendulum (``--system pendulum``, the main job) or the cart-pole (``--system cartpole``).

1. Model-based actor-critic on the system's raw state (angles, no velocities): the base task. It
   ends once it has learnt the swing-up (``--state-stop-return``) or at its env-step budget. Its
   final checkpoint carries ψ* and the Fisher F of its world model.
2. Model-based actor-critic on the system's pixels with ``--method bu`` from that checkpoint: ψ is
   loaded and the Bayesian-update constraint keeps it near ψ* while the new pixel encoder and
   decoder learn (and optionally ``--agent-from`` the state agent's actor and critic; the actor
   then keeps the state agent's ``--actor-loc-bound``, unless ``--stage-args`` names one). By
   default the base's transition stays frozen (``--freeze transition``) and REWO's initial
   phase reconstructs through the means, and through the measurement q_meas(z | y) alone as
   well (``--initial-phase-measurement``), with KL_z on from the start
   (``--initial-phase-kl-z``): the pixel agent's latent space is then the state
   agent's, so the state agent's actor, critic and reward model act on it from the start
   (docs/results.md, "One latent space: why the pixel stage freezes the transition"). It ends
   once it has learnt the swing-up (``--pixel-stop-return``) or at its env-step budget.

Both stages are :mod:`mbac_dssm.recipes.train_mbac` runs in ``<out>/state`` and
``<out>/pixels``, logged as the runs ``<name>-state`` and ``<name>-pixels`` (``<name>``: a
``--run-name`` in ``--stage-args``, else ``<out>``'s folder name). A finished stage (its
``summary.json``) is reused and a killed one resumed when the command is repeated::

    python recipes/curriculum_mbac.py --out runs/curriculum
    python recipes/curriculum_mbac.py --out runs/cartpole --system cartpole
    python recipes/curriculum_mbac.py --out runs/curriculum --pixel-env-steps 100000
    python recipes/curriculum_mbac.py --out runs/curriculum --state-stop-return 0  # whole budget

``--stage-args`` go to both stages, ``--pixel-args`` to the pixel stage alone (after
``--stage-args``); neither may name what the curriculum sets itself (``--env``, ``--seed``,
``--env-steps``, ``--minutes``, ...: use its own flags).

``<out>/summary.json`` holds the pixel agent's final 10-episode return beside the random
policy's and the state base's, and how well the pixel agent's latent space matches the state
agent's (``latent_alignment``: :func:`mbac_dssm.agents.transfer.transfer_alignment`).
"""
from __future__ import annotations

import dataclasses
import json
import shlex
from pathlib import Path
from typing import ClassVar, Literal

from mbac_dssm.agents.mbac import MBACConfig
from mbac_dssm.agents.presets import mbac_defaults, with_preset
from mbac_dssm.agents.transfer import transfer_alignment
from mbac_dssm.cli import (ConfigError, Groups, check_fields, error_boundary, given_flags,
                           parse_config)
from mbac_dssm.recipes import train_mbac as mbac
from mbac_dssm.recipes.command import RUN_ERRORS


PIXEL_ENV_STEPS = {"pendulum": 22_000, "cartpole": 100_000}
"""each system's default pixel budget (--pixel-env-steps)"""
PIXEL_BASE_FRAME_UPDATES = {"pendulum": 0, "cartpole": 1000}
"""each system's default --pixel-base-frame-updates"""


@dataclasses.dataclass
class Config:
    out: str = "runs/curriculum"
    """folder of the two stages (state/, pixels/) and of the summary"""
    system: Literal["pendulum", "cartpole"] = "pendulum"
    """the system both stages learn: its state task (<system>-state) is the base, its pixel
    task (<system>-pixels) the target"""
    seed: int = 0
    """seed of both stages"""
    preset: Literal["auto", "cpu", "full"] = "auto"
    """preset of both stages (auto: full on a GPU, cpu otherwise)"""
    method: Literal["pt", "bu"] = "bu"
    """how the pixel agent uses the state base's world model"""
    agent_from_base: bool = True
    """start the pixel agent's actor, critic and reward model from the state agent's (they act
    on the same latent space: ψ is shared and held near ψ*); off: only ψ transfers (the thesis'
    MBAC-DVBF-BU)"""
    state_env_steps: int = 150_000
    """env-step budget of the state base: a cap for the draws that balance late (the stage
    normally ends at --state-stop-return)"""
    state_stop_return: float = 750.0
    """the state base ends before its budget once it has learnt the swing-up: an evaluation
    (and its 10-episode check) reaching this return (--stop-return; 0: the whole budget)"""
    state_minutes: float = 0.0
    """safety cap on the state base's wall-clock minutes (0: none; where it binds the result
    depends on the machine, and both summaries say so: minutes_cap_bound)"""
    pixel_env_steps: int | None = None
    """env-step budget of the pixel agent (default: the system's, ``PIXEL_ENV_STEPS``: what the
    carried-over pendulum agent needs to balance, docs/results.md "The main job"; the published
    100k budget for the cart-pole)"""
    pixel_stop_return: float = 800.0
    """the pixel agent ends before its budget once it has learnt the swing-up: an evaluation
    (and its --pixel-check-episodes check) reaching this return (0: the whole budget)"""
    pixel_eval_every: int = 2000
    """pixel env steps between the pixel agent's evaluations (each one a chance to end at
    --pixel-stop-return)"""
    pixel_minutes: float = 0.0
    """safety cap on the pixel agent's wall-clock minutes (0: none)"""
    pixel_warmup_updates: int = 600
    """world-model-only updates of the pixel stage before its actor-critic trains
    (--warmup-updates of the MBAC recipe; --stage-args and --pixel-args override it): with the
    base's transition and KL_z, REWO's initial phase ends after ~550-650 updates with the pixel
    latent on the state agent's coordinates, so the carried-over agent can collect from there
    (docs/results.md, "The levers")"""
    pixel_warmup_restarts: int = 2
    """fresh starts of the pixel stage's frame encoder and decoders where its warm-up ends with
    KL_z above the state base's (--warmup-restarts of the MBAC recipe): the pixel latent then
    took the mirror image of the base's coordinates, where the carried-over agent pushes the
    wrong way (docs/results.md, "The mirror-image latent"); 0: none"""
    pixel_base_frame_updates: int | None = None
    """updates that fit the pixel stage's frame encoder and decoder to the state base's y on
    frames rendered from the base's replayed states, before its warm-up (--base-frame-updates
    of the MBAC recipe; default: the system's, ``PIXEL_BASE_FRAME_UPDATES``): the cart-pole's
    pole, a few pixels wide, never entered the pixel latent in the base's coordinates from the
    frames alone (docs/results.md, "The pixel cart-pole from its base's own frames"). With them
    the stage makes no warm-up restarts and its task parts learn at a tenth of the rate in
    REWO's initial phase (--new-lr-scale 0.1), which keeps the fitted y-level; 0: none"""
    freeze: tuple[str, ...] = ("transition",)
    """parts of ψ the pixel stage keeps at the base's (--freeze of the MBAC recipe; none: the
    thesis' bu, every part of ψ trained under the constraint)"""
    initial_phase_means: bool = True
    """the pixel stage's REWO initial phase reconstructs through the latents' means"""
    initial_phase_measurement: bool = True
    """the pixel stage's REWO initial phase also reconstructs through the measurement q_meas(z |
    y) alone (--initial-phase-measurement of the MBAC recipe): the frozen transition's sharp
    prediction leaves the fresh frame encoder a few per cent of the fused latent"""
    initial_phase_kl_z: bool = True
    """the pixel stage's REWO initial phase also minimises KL_z (--initial-phase-kl-z of the MBAC
    recipe): the frozen transition's prediction pins the fresh frame encoder's latent to the
    state agent's coordinates within a few hundred updates, which reconstruction alone leaves
    free"""
    noise_ramp_updates: int = 500
    """the pixel stage's draws reach their standard deviations over this many updates after REWO's
    initial phase (--noise-ramp-updates of the MBAC recipe): at once, the jump from the means
    moved the pixel latent off the state agent's coordinates for ~600 updates (docs/results.md,
    "Why every pixel stage first falls to 0")"""
    lambda_rec_step: float = 0.01
    """the pixel stage's largest change of log λ_rec per update (--lambda-rec-step of the MBAC
    recipe): at 0.1 λ_rec outpaces the 100-update average it is steered by and swings"""
    pixel_imagine_reward_share: float = 0.25
    """the share of the pixel stage's imagination starts drawn in proportion to the replayed
    reward (--imagine-reward-share of the MBAC recipe; the state preset's as well): the few
    rewarded decisions of the pixel replay then start a quarter of the imagined rollouts, and the
    carried-over agent relearns the catch in fewer updates (docs/results.md, "The levers")"""
    pixel_check_episodes: int = 20
    """episodes of the pixel stage's stop check and of its final evaluation (--final-episodes of
    the MBAC recipe; 10 in the state stage): over 10, with returns spread by ~100 over starts, a
    check at 800 stopped stages on a lucky draw, their finals 38-145 lower (docs/results.md, "The
    levers")"""
    stage_args: str = ""
    """further MBAC flags for both stages, e.g. "--init-steps 1000 --eval-every 4000" (the
    train_mbac.py flags)"""
    pixel_args: str = ""
    """further MBAC flags for the pixel stage alone, after --stage-args, e.g. "--collect-every
    60" (fewer updates per decision, so that 100k pixel env steps fit into --pixel-minutes 60)"""
    threads: int | None = None
    """CPU threads for torch (default: torch's choice, the machine's cores)"""
    progress: bool = True
    """show tqdm progress bars"""

    FLAG_GROUPS: ClassVar[Groups] = (
        ("run", "what runs, where", ("out", "system", "seed", "preset", "threads", "progress")),
        ("state base", "stage 1: MBAC on the system's raw state",
         ("state_env_steps", "state_stop_return", "state_minutes")),
        ("pixel stage", "stage 2: MBAC on the system's pixels, from the state base",
         ("method", "agent_from_base", "pixel_env_steps", "pixel_stop_return",
          "pixel_eval_every", "pixel_minutes", "pixel_warmup_updates", "pixel_warmup_restarts",
          "pixel_base_frame_updates", "freeze",
          "initial_phase_means", "initial_phase_measurement", "initial_phase_kl_z",
          "noise_ramp_updates", "lambda_rec_step", "pixel_imagine_reward_share",
          "pixel_check_episodes")),
        ("stage flags", "further MBAC flags for the stages", ("stage_args", "pixel_args")),
    )
    """the flags' sections in ``--help`` and ``--print-config``"""


def stage(folder: Path, **values) -> dict:
    """Run (or reuse, or resume) one MBAC run in ``folder``; its summary."""
    if (folder / "summary.json").is_file():
        return json.loads((folder / "summary.json").read_text())
    if (folder / "checkpoint.pt").is_file():
        return mbac.main(mbac.Resume(str(folder), progress=values["progress"]))
    return mbac.main(with_preset(MBACConfig, mbac_defaults, out=str(folder), **values))


OWN_FIELDS = ("env", "method", "init_from", "agent_from", "agent_from_reward", "env_steps",
              "stop_return", "minutes", "out", "seed", "preset", "threads", "progress")
"""MBAC fields the curriculum sets itself (its own flags name them)"""
PIXEL_OWN_FIELDS = (*OWN_FIELDS, "run_name", "eval_every")
"""... and those --pixel-args may not name either (the pixel stage's own flags set them)"""


def stage_flags(argv: str, flag: str, own: tuple[str, ...] = OWN_FIELDS) -> dict:
    """``{field: value}`` of the MBAC flags in ``argv``; refuses the fields the curriculum sets."""
    values = given_flags(MBACConfig, shlex.split(argv))
    owned = sorted(f"--{k.replace('_', '-')}" for k in values if k in own)
    if owned:
        raise ConfigError(f"{flag} may not name {', '.join(owned)}: the curriculum sets them "
                          f"(use its own flags, e.g. --seed, --pixel-env-steps, --pixel-minutes)")
    return values


def pixel_stage_values(cfg: Config, base: str, name: str, common: dict, pixel_only: dict
                       ) -> dict:
    """The pixel stage's MBAC values: the curriculum's own, then ``common`` (the stages' shared
    values and --stage-args), then --pixel-args (``pixel_only``), each overriding the one
    before; ``base`` is the state stage's checkpoint, ``name`` the run's logging name."""
    frames = (PIXEL_BASE_FRAME_UPDATES[cfg.system] if cfg.pixel_base_frame_updates is None
              else cfg.pixel_base_frame_updates)
    fitted = dict(base_frame_updates=frames, new_lr_scale=0.1) if frames else {}
    return dict(env=f"{cfg.system}-pixels", method=cfg.method, init_from=base,
                agent_from=base if cfg.agent_from_base else None,
                agent_from_reward=cfg.agent_from_base,
                env_steps=(PIXEL_ENV_STEPS[cfg.system] if cfg.pixel_env_steps is None
                           else cfg.pixel_env_steps),
                minutes=cfg.pixel_minutes, stop_return=cfg.pixel_stop_return,
                run_name=f"{name}-pixels",
                **{"freeze": tuple(cfg.freeze), "initial_phase_means": cfg.initial_phase_means,
                   "initial_phase_measurement": cfg.initial_phase_measurement,
                   "initial_phase_kl_z": cfg.initial_phase_kl_z,
                   "noise_ramp_updates": cfg.noise_ramp_updates,
                   "lambda_rec_step": cfg.lambda_rec_step,
                   "imagine_reward_share": cfg.pixel_imagine_reward_share,
                   "final_episodes": cfg.pixel_check_episodes,
                   "warmup_updates": cfg.pixel_warmup_updates,
                   "warmup_restarts": 0 if frames else cfg.pixel_warmup_restarts,
                   **fitted, **common,
                   "eval_every": cfg.pixel_eval_every, **pixel_only})


def main(cfg: Config) -> dict:
    out = Path(cfg.out)
    common = dict(seed=cfg.seed, preset=cfg.preset, threads=cfg.threads, progress=cfg.progress,
                  **stage_flags(cfg.stage_args, "--stage-args"))
    pixel_only = stage_flags(cfg.pixel_args, "--pixel-args", PIXEL_OWN_FIELDS)
    name = common.pop("run_name", None) or out.name  # the stages log as <name>-state, -pixels
    # 1. the base task: the system's raw state (angles, no velocities)
    state = stage(out / "state", env=f"{cfg.system}-state", env_steps=cfg.state_env_steps,
                  stop_return=cfg.state_stop_return, minutes=cfg.state_minutes,
                  run_name=f"{name}-state", **common)
    base = str(out / "state" / "checkpoint.pt")
    # 2. the target task: the system's pixels, ψ (and the constraint) from the base
    if cfg.agent_from_base and "actor_loc_bound" not in common:  # the loaded actor's own form
        saved = json.loads((out / "state" / "config.json").read_text())
        common["actor_loc_bound"] = float(saved.get("actor_loc_bound", 0.0))
    pixels = stage(out / "pixels", **pixel_stage_values(cfg, base, name, common, pixel_only))
    summary = {
        "pixel_return": pixels["eval_return"], "pixel_return_std": pixels["eval_return_std"],
        "random_return": pixels["random_return"], "state_base_return": state["eval_return"],
        "system": cfg.system, "method": cfg.method, "seed": cfg.seed,
        "pixel_env_steps": pixels["env_steps"],
        "state_env_steps": state["env_steps"],
        "wall_s": round(state["wall_s"] + pixels["wall_s"], 1),
        # True where a --minutes cap ended a stage: the figures then depend on the machine
        "minutes_cap_bound": bool(state.get("minutes_cap_bound") or
                                  pixels.get("minutes_cap_bound")),
        # does the pixel agent's z mean the state agent's z? (the carried-over agent needs it)
        "latent_alignment": transfer_alignment(out / "pixels" / "checkpoint.pt", base),
        "state": state, "pixels": pixels,
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


def cli(argv=None) -> dict:
    """Parse, check both stages' values before either runs (one ``error:`` line), run."""
    with error_boundary(*RUN_ERRORS):
        cfg = parse_config(Config, argv, description=__doc__)
        check_fields(cfg, non_negative=("seed", "state_stop_return", "state_minutes",
                                        "pixel_stop_return", "pixel_minutes",
                                        "pixel_warmup_updates", "pixel_warmup_restarts",
                                        "pixel_base_frame_updates", "noise_ramp_updates"),
                     positive=("lambda_rec_step",), unit=("pixel_imagine_reward_share",))
        pixel = pixel_stage_values(cfg, "", "", stage_flags(cfg.stage_args, "--stage-args"),
                                   stage_flags(cfg.pixel_args, "--pixel-args", PIXEL_OWN_FIELDS))
        if pixel["warmup_restarts"] and not pixel["initial_phase_kl_z"]:
            raise ConfigError("--no-initial-phase-kl-z: give --pixel-warmup-restarts 0 too (a "
                              "restart compares the warm-up's KL_z with the base's, and a warm-up "
                              "without KL_z does not minimise it: every start would be redrawn)")
        summary = main(cfg)
    print(json.dumps({k: v for k, v in summary.items() if k not in ("state", "pixels")},
                     indent=2))
    return summary


if __name__ == "__main__":
    cli()
