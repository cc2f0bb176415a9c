"""Frames rendered from a state base's replay: exact frames, a y-level that learns the base's."""
import pytest
import torch

from mbac_dssm.agents.base_frames import (base_replay_states, fit_frames_to_base,
                                          render_positions)
from mbac_dssm.agents.checkpoint import save_checkpoint
from mbac_dssm.data import DataError
from mbac_dssm.envs import make_env
from mbac_dssm.modules import MultiLevelDVBF, WorldModelConfig


@pytest.mark.parametrize("name", ["cartpole-pixels", "pendulum-pixels"])
def test_rendered_positions_are_the_frames_the_pixel_env_showed_at_those_states(name):
    env = make_env(name, max_steps=12, seed=3, reset_mode="random")
    played = env.rollout(12)
    env.close()
    physics = played["physics_state"]
    frames = render_positions(name, physics[:, :physics.shape[-1] // 2])
    assert frames.dtype == torch.uint8 and torch.equal(frames, played["pixels"])


def _small(obs_shape, **kw):
    return MultiLevelDVBF(WorldModelConfig(obs_shape=obs_shape, d_y=4, d_z=3, z_hidden=(16,),
                                           y_dec_hidden=(16,), transition_hidden=(16,),
                                           init_hidden=(16,), vector_hidden=(32,), **kw))


def test_the_frame_encoder_learns_the_bases_y_and_leaves_psi_as_it_was():
    torch.manual_seed(0)
    base = _small((2,)).eval()
    model = _small((3, 32, 32), conv_channels=(8, 16, 16))
    angles = torch.rand(900, 1) * 6.283 - 3.1416
    frames = render_positions("pendulum-pixels", angles)
    observations = torch.cat([angles.cos(), angles.sin()], -1)
    psi = {n: p.detach().clone() for n, p in model.psi_named_parameters()}
    with torch.no_grad():
        target = base.encode(observations[700:]).loc
    assert target.std(0).min() > 0.05  # the base's y varies with the angle: something to learn

    def y_error():
        with torch.no_grad():
            return (model.encode(frames[700:]).loc - target).pow(2).mean() / target.var(0).mean()

    before = y_error()
    summary = fit_frames_to_base(model, base, frames[:700], observations[:700], updates=300,
                                 batch_size=64, lr=2e-3)
    after = y_error()
    assert after < 0.1 < before, (before, after)  # held-out frames: 1 - R² of the base's y
    assert summary["rec"] < 0.8 * summary["rec_naive"]  # the decoder draws the pendulum
    assert all(torch.equal(p, psi[n]) for n, p in model.psi_named_parameters())
    assert all(torch.equal(p, q) for p, q in zip(model.y_decoder.parameters(),
                                                 base.y_decoder.parameters()))


def test_a_pixel_base_or_a_base_without_replay_is_refused(tmp_path):
    for name, ckpt in (("pixels", {"config": {"env": "pendulum-pixels"},
                                   "replay": {"folder": "replay-4", "len": 4}}),
                       ("sequence", {"config": {"env": "pendulum-state"}})):
        save_checkpoint(ckpt, tmp_path / f"{name}.pt")
        with pytest.raises(DataError, match="state-task MBAC run"):
            base_replay_states(tmp_path / f"{name}.pt")
    with pytest.raises(ValueError, match="pixel model to a state base"):
        fit_frames_to_base(_small((2,)), _small((2,)), torch.zeros(1), torch.zeros(1), updates=1)


def test_a_pixel_stage_fits_its_frames_to_its_state_bases_replay_once(tmp_path):
    from mbac_dssm.agents.checkpoint import load_checkpoint
    from mbac_dssm.agents.presets import mbac_defaults, with_preset
    from mbac_dssm.cli import ConfigError
    from mbac_dssm.recipes import train_mbac as mbac

    def config(**values):
        return with_preset(mbac.Config, mbac_defaults, **values)

    tiny = dict(init_steps=40, warmup_updates=2, traj_len=20, collect_every=2, eval_every=10_000,
                eval_episodes=1, final_episodes=1, checkpoint_every=100, batch_size=4, seq_len=8,
                d_y=4, d_z=3, conv_channels=(8, 8, 8), threads=1, progress=False, env_steps=160)
    mbac.main(config(env="pendulum-state", out=str(tmp_path / "base"), **tiny))
    base = str(tmp_path / "base" / "checkpoint.pt")
    pixels = dict(env="pendulum-pixels", method="bu", init_from=base, **tiny)
    summary = mbac.main(config(out=str(tmp_path / "px"), base_frame_updates=5, warmup_restarts=0,
                               **pixels))
    assert summary["env"] == "pendulum-pixels"
    fitted = load_checkpoint(tmp_path / "px" / "checkpoint.pt")["counters"]["base_frames"]
    assert fitted["frames"] == load_checkpoint(base)["replay"]["len"] > 0
    assert fitted["rec"] > 0 and fitted["kl_y"] >= 0
    for bad, match in ((dict(env="pendulum-state", method="bu", init_from=base),
                        "give a pixel --env"),
                       (dict(pixels, warmup_restarts=2, initial_phase_kl_z=True),
                        "give --warmup-restarts 0")):
        with pytest.raises(ConfigError, match=match):
            mbac.main(config(out=str(tmp_path / "x"), base_frame_updates=5,
                             **{**tiny, **bad}))
