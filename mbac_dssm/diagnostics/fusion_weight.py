"""How much a pre-trained ψ lets the frames in: the fusion weight of the measurement at step 0.

For a fresh pixel world model and for the same model with ψ (z-encoder, transition, initial
network) loaded from a base checkpoint, on validation episodes of a pixel dataset: the mean std
of ``q_meas(z | y)`` (y from the frame encoder), of ``q_trans(z' | z, u)`` (z ~ N(0, I)), and the
measurement's weight in the precision-weighted fusion, ``σ_trans² / (σ_meas² + σ_trans²)``,
before any training. A small weight means the posterior follows the transition and the new frame
encoder gets little gradient (docs/results.md, "Figure 5.4").

    python -m mbac_dssm.diagnostics fusion_weight --base runs/ps-a/checkpoint.pt \\
        --data data/pendulum-pixels-cpu
"""
from __future__ import annotations

import torch

from mbac_dssm.agents.checkpoint import load_checkpoint
from mbac_dssm.agents.presets import sequence_model_preset
from mbac_dssm.agents.transfer import load_psi
from mbac_dssm.data.dataset import SequenceDataset
from mbac_dssm.diagnostics.common import diagnostic_parser
from mbac_dssm.modules import MultiLevelDVBF, WorldModelConfig


def main(argv: list[str] | None = None) -> None:
    parser = diagnostic_parser(__name__, __doc__)
    parser.add_argument("--base", required=True, help="base checkpoint holding ψ")
    parser.add_argument("--data", required=True, help="pixel dataset folder")
    parser.add_argument("--preset", default="cpu", help="sequence-model preset of the pixel model")
    parser.add_argument("--episodes", type=int, default=8, help="validation episodes read")
    args = parser.parse_args(argv)
    torch.manual_seed(0)
    base = load_checkpoint(args.base)
    wm_cfg = base["world_model_config"]
    data = SequenceDataset(args.data)
    preset = sequence_model_preset(data.env_name, args.preset)
    ep = data.episodes("val", args.episodes)
    x, u = ep[data.obs_key], ep["action"]
    for name in ("fresh", "pre-trained ψ"):
        torch.manual_seed(0)
        wm = MultiLevelDVBF(WorldModelConfig.from_dict({  # ψ's sizes from the base: ψ fits
            **{k: wm_cfg[k] for k in ("d_y", "d_z", "k_init", "z_hidden", "transition_hidden",
                                      "init_hidden")},
            "obs_shape": tuple(x.shape[-3:]), "conv_channels": preset["conv_channels"],
            "obs_scale": preset["obs_scale"]}))
        if name != "fresh":
            load_psi(wm, base["world_model"])
        with torch.no_grad():
            y_loc, _ = wm.encode(x)
            m_loc, m_scale = wm.z_encoder(y_loc)
            _, t_scale = wm.filter_prior(torch.randn(*x.shape[:2], wm.config.d_z), u)
        weight = t_scale.pow(2) / (m_scale.pow(2) + t_scale.pow(2))
        print(f"{name:14s} q_meas std {m_scale.mean():.3f}   q_trans std {t_scale.mean():.3f}   "
              f"measurement weight in the fusion {weight.mean():.3f}")


if __name__ == "__main__":
    main()
