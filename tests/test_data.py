"""Sequence datasets: collection, disk round trip, windows, refusals, pictures."""
import json
import subprocess
import sys

import pytest
import torch

from mbac_dssm.data import SequenceDataset, collect_dataset, show_dataset
from mbac_dssm.data.__main__ import main as data_cli


@pytest.fixture(scope="module")
def pixel_dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("data") / "pix"
    return collect_dataset("pendulum-pixels", episodes=6, steps=30, out=out, seed=1,
                           progress=False)


def test_dataset_round_trips_through_disk(pixel_dataset):
    reopened = SequenceDataset(pixel_dataset.path)
    meta = json.loads((pixel_dataset.path / "dataset.json").read_text())
    assert meta["splits"] == {"train": 5, "val": 1} and meta["obs_key"] == "pixels"
    eps = reopened.episodes("train")
    assert eps.shape == (5, 30) and eps["pixels"].dtype == torch.uint8
    assert eps["pixels"].shape == (5, 30, 3, 32, 32)
    assert torch.equal(eps["episode"][:, 0], torch.arange(5))
    assert torch.equal(eps["step"][0], torch.arange(30))
    val = reopened.episodes("val")
    assert val["episode"].unique().tolist() == [5]
    # the data are the env's: re-simulating episode 0 with the same seeds gives the same frames
    from mbac_dssm.envs import make_env
    from mbac_dssm.envs.policies import UniformRandomPolicy
    env = make_env("pendulum-pixels", seed=1, max_steps=30, reset_mode="random")
    again = env.rollout(30, policy=UniformRandomPolicy(env.action_spec, seed=2))
    assert torch.equal(again["pixels"], eps["pixels"][0])
    assert torch.equal(again["action"], eps["action"][0])


def test_loader_gives_contiguous_windows_inside_one_episode(pixel_dataset):
    batch = pixel_dataset.loader("train", batch_size=16, seq_len=12).sample()
    assert batch.shape == (16, 12)
    assert (batch["episode"] == batch["episode"][:, :1]).all()
    assert (batch["step"].diff(dim=1) == 1).all()
    starts = torch.cat([pixel_dataset.loader("train", 64, 12).sample()["step"][:, 0]
                        for _ in range(5)])
    assert starts.min() == 0 and starts.max() == 30 - 12  # every window start is reachable


def test_loader_rejects_windows_longer_than_episodes(pixel_dataset):
    with pytest.raises(ValueError, match=r"\[1, 30\]"):
        pixel_dataset.loader("train", 4, 31)


def test_collecting_into_a_non_empty_folder_refuses_unless_overwrite(tmp_path):
    out = tmp_path / "ds"
    collect_dataset("pendulum-state", episodes=3, steps=5, out=out, progress=False)
    marker = out / "dataset.json"
    before = marker.read_text()
    with pytest.raises(FileExistsError, match="--overwrite"):
        collect_dataset("pendulum-state", episodes=4, steps=6, out=out, progress=False)
    assert marker.read_text() == before  # nothing lost
    ds = collect_dataset("pendulum-state", episodes=4, steps=6, out=out, overwrite=True,
                         progress=False)
    assert ds.steps == 6 and ds.num_episodes("train") == 3


def test_state_datasets_follow_section_4_1_2(tmp_path):
    pend = collect_dataset("pendulum-state", episodes=40, steps=5, out=tmp_path / "p",
                           progress=False, init_velocity=6.0)
    start = torch.cat([pend.episodes(s)["physics_state"][:, 0] for s in ("train", "val")])
    assert start[:, 1].abs().max() <= 6.0 and start[:, 1].std() > 2.5  # uniform velocity
    assert start[:, 0].std() > 1.2  # uniform angle
    cart = collect_dataset("cartpole-state", episodes=4, steps=5, out=tmp_path / "c",
                           progress=False)
    assert (cart.episodes("train")["observation"][:, 0, 2] > 0.99).all()  # upright start


def test_cli_collects_and_shows(tmp_path, capsys):
    out = tmp_path / "cli"
    assert data_cli(["collect", "--env", "cartpole-state", "--episodes", "4", "--steps", "20",
                     "--out", str(out), "--seed", "3"]) == 0
    assert "cartpole-state" in capsys.readouterr().out
    png = tmp_path / "show.png"
    assert data_cli(["show", str(out), "--out", str(png), "--episodes", "2"]) == 0
    assert png.stat().st_size > 10_000 and png.read_bytes()[:4] == b"\x89PNG"
    proc = subprocess.run([sys.executable, "-m", "mbac_dssm.data", "collect", "--env",
                           "cartpole-state", "--episodes", "4", "--steps", "20", "--out",
                           str(out)], capture_output=True, text=True)
    assert proc.returncode == 2 and "--overwrite" in proc.stderr


def test_show_draws_pixel_frames(pixel_dataset, tmp_path):
    png = show_dataset(pixel_dataset.path, tmp_path / "frames.png", episodes=2)
    assert png.stat().st_size > 10_000


def test_opening_a_folder_that_is_not_a_dataset_says_how_to_make_one(tmp_path):
    with pytest.raises(FileNotFoundError, match="mbac_dssm.data collect"):
        SequenceDataset(tmp_path)


def _replay_with_one_reward(tmp_path, episodes=6, steps=20, rewarded=(3, 7)):
    """A replay of ``episodes`` x ``steps`` decisions whose only reward is at ``rewarded``
    (episode, step; None: no reward)."""
    from tensordict import TensorDict
    from mbac_dssm.data.replay import make_replay_buffer
    n = episodes * steps
    reward = torch.zeros(n, 1)
    if rewarded is not None:
        reward[rewarded[0] * steps + rewarded[1]] = 1.0
    data = TensorDict({"observation": torch.arange(n, dtype=torch.float32)[:, None],
                       "episode": torch.arange(n) // steps, "step": torch.arange(n) % steps,
                       ("next", "reward"): reward}, [n])
    buffer = make_replay_buffer(tmp_path / "replay", 1000, seq_len=8)
    buffer.extend(data)
    return buffer


def test_rewarded_windows_hold_the_reward_and_stay_inside_their_episode(tmp_path):
    from mbac_dssm.data.replay import replay_loader
    torch.manual_seed(0)
    buffer = _replay_with_one_reward(tmp_path)
    uniform, rewarded = (replay_loader(buffer, 8, 8, rewarded_share=s) for s in (0.0, 0.25))
    held = {0.0: 0.0, 0.25: 0.0}
    starts = set()
    for _ in range(200):
        for share, loader in ((0.0, uniform), (0.25, rewarded)):
            batch = loader.sample()
            assert batch.batch_size == (8, 8)
            assert (batch["episode"] == batch["episode"][:, :1]).all()
            assert (batch["step"] == batch["step"][:, :1] + torch.arange(8)).all()
            hits = (batch["next", "reward"].squeeze(-1) > 0).any(-1)
            held[share] += float(hits.sum()) / 200
            if share:
                assert hits[-2:].all()  # round(0.25 x 8) windows hold the reward
                starts.update(batch["step"][-2:, 0].tolist())
    # uniform: 8 windows x 8 of the 6 x 13 starts hold it, ~0.82 a batch; rewarded: 2 + that
    assert 0.5 < held[0.0] < 1.2 and 2.5 < held[0.25] < 3.3
    assert starts == set(range(0, 8))  # the reward at step 7: every place in the window


def test_rewarded_windows_fall_back_to_uniform_without_reward_and_refuse_a_bad_share(tmp_path):
    from mbac_dssm.data.replay import replay_loader
    buffer = _replay_with_one_reward(tmp_path, rewarded=None)
    batch = replay_loader(buffer, 4, 8, rewarded_share=1.0).sample()
    assert batch.batch_size == (4, 8) and not (batch["next", "reward"] > 0).any()
    with pytest.raises(ValueError, match="rewarded_share"):
        replay_loader(buffer, 4, 8, rewarded_share=1.5)
