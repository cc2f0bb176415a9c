"""Where in a transferred run's warm-up its latent space takes the base's coordinates.

    python -m mbac_dssm.diagnostics warmup_alignment runs/curriculum/pixels --updates 1500
    python -m mbac_dssm.diagnostics warmup_alignment runs/curriculum/pixels \\
        --set initial_phase_kl_z=false            # the same warm-up without KL_z's initial phase

Replays the world-model warm-up of the run in the folder from its ``config.json`` alone (its
base, seed and every value; ``--set FIELD=VALUE`` changes one, e.g. the lever under test) in a
temporary folder: the random warm-up data, then ``--updates`` world-model updates. Every
``--every`` updates it prints a JSON row: the reconstruction, KL_z (how far the latent is from
what the transition foresees), REWO's phase and λ_rec, the measurement's share of the fusion per
dimension of z (``meas_share``: :func:`~mbac_dssm.diagnostics.latent_probe.filter_levels`; near 0
the filter runs open loop there), and
:func:`mbac_dssm.evaluation.metrics.latent_alignment` of the model against its base on the
random-action episodes :func:`mbac_dssm.agents.transfer.transfer_alignment` plays (identity R²:
1 where z is the base's z, which the carried-over actor, critic and reward model need). With
``--eval-every`` the carried-over agent also plays ``--eval-episodes`` evaluation episodes.
The run itself is not touched.
"""
from __future__ import annotations

import dataclasses
import json
import tempfile
from pathlib import Path

import torch

from mbac_dssm.agents.mbac import MBACAgent, MBACConfig
from mbac_dssm.agents.transfer import alignment_episodes, world_model_of
from mbac_dssm.cli import config_from_dict
from mbac_dssm.diagnostics.common import diagnostic_parser
from mbac_dssm.diagnostics.latent_probe import filter_levels
from mbac_dssm.envs import get_task
from mbac_dssm.evaluation.metrics import latent_alignment


def _assignment(text: str) -> tuple[str, object]:
    name, sep, value = text.partition("=")
    if not sep:
        raise SystemExit(f"error: --set takes FIELD=VALUE, got {text!r}")
    try:
        return name, json.loads(value)
    except json.JSONDecodeError:
        return name, value


def warmup_rows(cfg: MBACConfig, updates: int, every: int, *, eval_every: int = 0,
                eval_episodes: int = 3, episodes: int = 6, seed: int = 1):
    """Run ``cfg``'s random warm-up data and ``updates`` world-model updates; yield a row every
    ``every`` updates (and after the first)."""
    base_model, _ = world_model_of(cfg.init_from)
    played = alignment_episodes(cfg.env, cfg.action_repeat, episodes=episodes, seed=seed)
    obs_key = "pixels" if "pixels" in played.keys() else "observation"
    torch.manual_seed(cfg.seed)  # as the recipe does: the run's own initial weights and draws
    agent = MBACAgent(cfg)
    try:
        agent.collect_warmup()
        agent.fit_base_frames()
        while agent.updates < updates:
            logs = agent.update(train_agent=False)
            n = agent.updates
            if n % every and n != 1:
                continue
            model = agent.world_model.eval()
            with torch.no_grad():
                aligned = latent_alignment(model, base_model, played, obs_key,
                                           domain=get_task(cfg.env).domain)
                share = filter_levels(agent, played)[1]
            model.train()
            row = {"update": n, "rec": logs["rec"], "kl_z": logs["kl_z"],
                   "initial_phase": agent.rewo.initial_phase,
                   "lambda_rec": agent.rewo.lambda_rec,
                   "meas_share": [round(v, 4) for v in share.tolist()], **aligned}
            if eval_every and n % eval_every == 0:
                row["eval_return"] = agent.evaluate(eval_episodes)["return_standard"]
            yield row
    finally:
        agent.close()


def main(argv: list[str] | None = None) -> None:
    parser = diagnostic_parser(__name__, __doc__)
    parser.add_argument("run", help="a transferred MBAC run folder (its config.json names the "
                                    "base: --init-from)")
    parser.add_argument("--updates", type=int, default=1500, help="world-model updates to run")
    parser.add_argument("--every", type=int, default=100, help="updates between rows")
    parser.add_argument("--eval-every", type=int, default=0,
                        help="updates between evaluations of the carried-over agent (0: none)")
    parser.add_argument("--eval-episodes", type=int, default=3)
    parser.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                        help="change one of the run's values (JSON), e.g. seed=7")
    parser.add_argument("--threads", type=int, help="torch threads (default: the run's)")
    args = parser.parse_args(argv)
    saved = json.loads((Path(args.run) / "config.json").read_text())
    if not saved.get("init_from"):
        raise SystemExit(f"error: {args.run} names no base (--init-from): nothing to align to")
    if args.updates < 1 or args.every < 1:
        raise SystemExit("error: --updates and --every must be at least 1")
    changes = dict(_assignment(text) for text in args.set)
    unknown = sorted(set(changes) - {f.name for f in dataclasses.fields(MBACConfig)})
    if unknown:
        raise SystemExit(f"error: --set {', '.join(unknown)}: not an MBAC field")
    base = changes.get("init_from", saved["init_from"])
    if not Path(base).is_file():
        raise SystemExit(f"error: the run's base {base} is not found from here: run this where "
                         f"the run was started, or give --set init_from=PATH")
    threads = torch.get_num_threads()
    with tempfile.TemporaryDirectory() as tmp:
        cfg = config_from_dict(MBACConfig, {**saved, **changes, "out": tmp, "progress": False})
        torch.set_num_threads(args.threads or cfg.threads or threads)
        try:
            for row in warmup_rows(cfg, args.updates, args.every, eval_every=args.eval_every,
                                   eval_episodes=args.eval_episodes):
                print(json.dumps({k: round(v, 4) if isinstance(v, float) else v
                                  for k, v in row.items()}), flush=True)
        finally:
            torch.set_num_threads(threads)


if __name__ == "__main__":
    main()
