"""Logging that survives a sweep (issue 13): a killed and resumed run's CSV logs equal an
uninterrupted run's (no repeated rows), the config is logged as hparams, the rollout video goes
through the logger, and --project / --run-name place a run's logs."""
import dataclasses
import signal
from pathlib import Path

import numpy as np
import pytest
import torch

from mbac_dssm.agents.checkpoint import load_checkpoint
from mbac_dssm.agents.mbac import MBACConfig
from mbac_dssm.agents.presets import sequence_model_defaults, with_preset
from mbac_dssm.cli import ConfigError, config_from_dict
from mbac_dssm.data import collect_dataset
from mbac_dssm.recipes import train_sequence_model as seq
from mbac_dssm.recipes.logs import log_video, logger_state, make_logger
from test_faults import TINY_MBAC, _mbac  # the real recipe in a process that a save can kill

MBAC_ARGS = [*TINY_MBAC, "--log-every", "1", "--checkpoint-every", "4"]
"""16 updates (4 of warm-up), a row every update, checkpoints after the random warm-up data and
at updates 4, 8, 12, 16, evaluations at env steps 160 (after update 4), 320, 480"""


def csv_rows(folder: Path) -> dict[str, list[tuple[int, str]]]:
    """``{file: [(step, value), ...]}`` of every CSV file of a log folder."""
    return {p.relative_to(folder).as_posix(): [(int(s), v) for s, v in (
        line.split(",") for line in p.read_text().splitlines())]
        for p in sorted(folder.rglob("*.csv"))}


def assert_same_log(got: dict, want: dict) -> None:
    """The same files, each with strictly increasing steps, the same steps and (except wall
    time) the same values. The ETA is a clock reading too, logged where its costs are known
    (a resumed run measures them anew): only its order is compared."""
    timeless = lambda names: sorted(n for n in names if not n.endswith("eta_s.csv"))  # noqa: E731
    assert timeless(got) == timeless(want)  # an ETA row needs costs timed first: maybe none
    for name, rows in got.items():
        steps = [s for s, _ in rows]
        assert steps == sorted(set(steps)), f"{name} repeats or reorders steps: {steps}"
        if name.endswith("eta_s.csv"):
            continue
        assert steps == [s for s, _ in want[name]], name
        if not name.endswith("wall_s.csv"):
            assert rows == want[name], name


def test_a_killed_and_resumed_mbac_run_logs_what_an_uninterrupted_one_does(tmp_path):
    args = [*MBAC_ARGS, "--no-overlap-actor-critic"]  # the serial step: a row per update
    whole, cut = tmp_path / "whole", tmp_path / "cut"
    done = _mbac(["--out", str(whole), *args])
    assert done.returncode == 0, done.stderr[-3000:]
    # killed inside its third save (update 8): the checkpoint of update 4 survives, and after it
    # the evaluation at 160 and rows 5-8, some in files the actor-critic began after update 4
    killed = _mbac(["--out", str(cut), *args], KILL_STAGE="in-checkpoint", KILL_AT="3")
    assert killed.returncode == -signal.SIGKILL, killed.stderr[-3000:]
    assert load_checkpoint(cut / "checkpoint.pt")["counters"]["updates"] == 4
    before = csv_rows(cut / "logs")
    assert before["scalars/eval/return_standard.csv"][0][0] == 160
    assert [s for s, _ in before["scalars/train/update.csv"]][-1] == 8
    resumed = _mbac(["--resume", str(cut), "--no-progress"])
    assert resumed.returncode == 0, resumed.stderr[-3000:]

    want, got = csv_rows(whole / "logs"), csv_rows(cut / "logs")
    assert [s for s, _ in want["scalars/eval/return_standard.csv"]] == [160, 320, 480]
    assert [s for s, _ in want["scalars/train/loss_actor.csv"]] == list(range(5, 17))
    assert_same_log(got, want)
    # the config as hparams, logged once by the fresh run
    hparams = (cut / "logs" / "texts" / "hparams0.txt").read_text().splitlines()
    assert "run_name: cut" in hparams and "env: pendulum-state" in hparams
    assert "log_every: 1" in hparams and not (cut / "logs" / "texts" / "hparams1.txt").exists()
    # the rollout video through the logger: mp4 with torchcodec, else the frames' tensor
    videos = list((cut / "logs" / "videos").rglob("rollout_480.*"))
    assert len(videos) == 1, videos
    if videos[0].suffix == ".pt":
        video = torch.load(videos[0], weights_only=True)
        assert video.dtype == torch.uint8 and video.shape[:1] == (1,) and video.shape[2] == 3
    assert videos[0].stat().st_size > 1000 and (cut / "rollout.gif").stat().st_size > 1000


def test_a_killed_and_resumed_run_with_the_overlapped_actor_critic_logs_the_same(tmp_path):
    """With the actor-critic in its own process the resume is as exact: the checkpoint waits for
    the worker and holds its critic, optimisers and generator. Killed inside its fourth save
    (update 12): the checkpoint of update 8 holds a worker that had run three steps."""
    args = [*MBAC_ARGS, "--overlap-actor-critic"]
    whole, cut = tmp_path / "whole", tmp_path / "cut"
    done = _mbac(["--out", str(whole), *args])
    assert done.returncode == 0, done.stderr[-3000:]
    killed = _mbac(["--out", str(cut), *args], KILL_STAGE="in-checkpoint", KILL_AT="4")
    assert killed.returncode == -signal.SIGKILL, killed.stderr[-3000:]
    survived = load_checkpoint(cut / "checkpoint.pt")
    assert survived["counters"]["updates"] == 8
    assert survived["actor_critic_worker_rng"] is not None
    resumed = _mbac(["--resume", str(cut), "--no-progress"])
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    want, got = csv_rows(whole / "logs"), csv_rows(cut / "logs")
    # a row carries the worker's last finished step: the one before it, or its own at a drain
    assert len(want["scalars/train/loss_actor.csv"]) >= 6
    assert_same_log(got, want)
    a, b = load_checkpoint(whole / "checkpoint.pt"), load_checkpoint(cut / "checkpoint.pt")
    assert torch.equal(a["actor_critic_worker_rng"], b["actor_critic_worker_rng"])
    for k, v in a["agent"].items():
        assert torch.equal(v, b["agent"][k]), k


@pytest.fixture(scope="module")
def tiny_state_data(tmp_path_factory):
    out = tmp_path_factory.mktemp("d") / "pend"
    collect_dataset("pendulum-state", episodes=12, steps=40, out=out, seed=0, progress=False)
    return out


def test_a_resumed_sequence_model_run_logs_into_its_project_folder_without_repeats(
        tiny_state_data, tmp_path, monkeypatch, die_at_second_save):
    sweep = tmp_path / "sweep"

    def config(out, name):
        return with_preset(seq.Config, sequence_model_defaults, env="pendulum-state",
                           data=str(tiny_state_data), updates=10, d_z=3, batch_size=8,
                           seq_len=10, val_every=5, log_every=1, fisher_batches=1,
                           progress=False, threads=1, out=str(tmp_path / out),
                           project=str(sweep), run_name=name)

    seq.main(config("whole", "whole"))
    die_at_second_save(seq)  # the checkpoint at update 5 survives
    with pytest.raises(KeyboardInterrupt):
        seq.main(config("cut", "cut"))
    monkeypatch.undo()
    assert [s for s, _ in csv_rows(sweep / "cut")["scalars/train/rec.csv"]] == list(range(1, 11))
    seq.main(seq.Resume(str(tmp_path / "cut"), progress=False))
    assert not (tmp_path / "cut" / "logs").exists()  # --project: the logs live in the sweep
    want, got = csv_rows(sweep / "whole"), csv_rows(sweep / "cut")
    assert [s for s, _ in got["scalars/val/mse30.csv"]] == [5, 10]
    assert_same_log(got, want)
    assert "run_name: cut" in (sweep / "cut" / "texts" / "hparams0.txt").read_text()
    with pytest.raises(ConfigError, match="already holds the logs"):  # another run, same name
        seq.main(config("other", "cut"))


def test_restore_cuts_each_file_back_to_the_checkpoint_and_removes_later_files(tmp_path):
    cfg = MBACConfig(out=str(tmp_path / "run"))
    logger = make_logger(cfg, cfg.out)
    logger.log_scalar("train/rec", 1.0, step=1)
    state = logger_state(logger)
    logger.log_scalar("train/rec", 2.0, step=2)
    logger.log_scalar("train/loss_actor", 3.0, step=2)
    assert log_video(logger, "eval/rollout", np.zeros((4, 6, 8, 3), np.uint8), step=2)
    make_logger(cfg, cfg.out, state)  # as a resume does: restore_logger(logger, state)
    folder = tmp_path / "run" / "logs"
    assert csv_rows(folder) == {"scalars/train/rec.csv": [(1, "1.0")]}
    assert not list((folder / "videos").rglob("*.*"))
    # a fresh run in a folder whose run died before its first checkpoint starts an empty log
    make_logger(cfg, cfg.out)
    assert csv_rows(folder) == {} and (folder / "texts" / "hparams0.txt").is_file()


def test_runs_saved_before_the_logging_fields_resume_with_their_defaults():
    saved = dataclasses.asdict(MBACConfig(out="runs/old", log_every=7))
    for name in ("project", "run_name", "log_every"):
        del saved[name]
    cfg = config_from_dict(MBACConfig, saved)
    assert (cfg.project, cfg.run_name, cfg.log_every) == ("", "old", 50)
    with pytest.raises(ValueError, match="missing fields"):  # any other field is still required
        config_from_dict(MBACConfig, {k: v for k, v in saved.items() if k != "gamma"})


def test_runs_saved_with_a_removed_lever_resume_where_it_was_off_and_are_refused_where_on():
    saved = {**dataclasses.asdict(MBACConfig(out="runs/old")), "imagine_noise": 1.0,
             "expl_epsilon": 0.0, "freeze_reward": False, "actor_critic_updates": 1,
             "initial_phase_measurement_every": 1}
    assert config_from_dict(MBACConfig, saved).out == "runs/old"
    with pytest.raises(ValueError, match="--expl-epsilon 0.25, which was removed"):
        config_from_dict(MBACConfig, {**saved, "expl_epsilon": 0.25})
    with pytest.raises(ValueError, match="--initial-phase-measurement-every 4, which was removed"):
        config_from_dict(MBACConfig, {**saved, "initial_phase_measurement_every": 4})
