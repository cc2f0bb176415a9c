"""Fault injection on the real recipes at tiny sizes (issue 12): kills at random points and inside
every stage of a save, damaged and hostile files at every path a recipe reads, and bad command
lines. Each case ends either in a run identical to an uninterrupted one, or in a one-line
``error:`` (exit code 2, no traceback) before any work."""
import os
import pickle
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from mbac_dssm.agents.checkpoint import load_checkpoint
from mbac_dssm.data import collect_dataset, read_memmap_tree

TINY_MBAC = ["--env", "pendulum-state", "--env-steps", "480", "--init-steps", "40",
             "--warmup-updates", "4", "--traj-len", "20", "--collect-every", "3",
             "--eval-every", "160", "--eval-episodes", "1", "--final-episodes", "1",
             "--checkpoint-every", "2", "--batch-size", "4", "--seq-len", "8", "--d-y", "4",
             "--d-z", "3", "--imagine-starts", "16", "--horizon", "3", "--threads", "1",
             "--no-progress"]

DRIVER = r'''
import os, signal, sys
from pathlib import Path
from mbac_dssm.agents import mbac
from mbac_dssm.recipes import train_mbac as recipe

stage, at = os.environ.get("KILL_STAGE", ""), int(os.environ.get("KILL_AT", "0"))
calls = {"dump": 0, "save": 0}

def die():
    os.kill(os.getpid(), signal.SIGKILL)

def dump_replay(buffer, folder, _dump=mbac.dump_replay):
    calls["dump"] += 1
    if calls["dump"] == at and stage == "in-replay":   # half a snapshot on disk
        tmp = Path(folder).with_name(f".{Path(folder).name}.tmp-{os.getpid()}")
        tmp.mkdir(parents=True)
        (tmp / "meta.json").write_text("{")
        die()
    info = _dump(buffer, folder)
    if calls["dump"] == at and stage == "after-replay":  # snapshot done, checkpoint not
        die()
    return info

def save_checkpoint(payload, path, _save=mbac.save_checkpoint):
    calls["save"] += 1
    if calls["save"] == at and stage == "in-checkpoint":  # half a checkpoint file
        Path(path).with_name(f".{Path(path).name}.tmp-{os.getpid()}").write_bytes(b"PK\x03")
        die()
    out = _save(payload, path)
    if calls["save"] == at and stage == "after-checkpoint":  # before config.json and cleanup
        die()
    return out

mbac.dump_replay, mbac.save_checkpoint = dump_replay, save_checkpoint
recipe.cli(argv=sys.argv[1:])
'''


def _env(**extra):
    return {**os.environ, "MUJOCO_GL": "egl", "OMP_NUM_THREADS": "1", **extra}


def _mbac(args, **kill):
    return subprocess.run([sys.executable, "-c", DRIVER, *args], env=_env(**kill),
                          capture_output=True, text=True, timeout=300)


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    out = tmp_path_factory.mktemp("mbac") / "whole"
    done = _mbac(["--out", str(out), *TINY_MBAC])
    assert done.returncode == 0, done.stderr[-3000:]
    return out


def _weights(folder):
    ckpt = load_checkpoint(Path(folder) / "checkpoint.pt")
    return ckpt, {f"{k}.{n}": t for k in ("world_model", "agent") for n, t in ckpt[k].items()}


def _replay_matches_counters(folder):
    ckpt = load_checkpoint(Path(folder) / "checkpoint.pt")
    replay = read_memmap_tree(Path(folder) / ckpt["replay"]["folder"], ckpt["replay"]["len"])
    assert len(replay) == ckpt["counters"]["decisions"] == ckpt["replay_len"]
    episodes, steps = replay["episode"].view(-1, 20), replay["step"].view(-1, 20)
    assert torch.equal(episodes[:, 0], torch.arange(ckpt["counters"]["episodes"]))
    assert (episodes == episodes[:, :1]).all() and (steps == torch.arange(20)).all()
    assert not list(Path(folder).glob(".*tmp-*")), "stale temporary files were left"
    assert [p.name for p in Path(folder).glob("replay-*")] == [ckpt["replay"]["folder"]]


def test_kills_at_random_points_and_inside_every_save_stage_resume_to_the_same_run(
        uninterrupted, tmp_path):
    out = tmp_path / "killed"
    fresh, resume = ["--out", str(out), *TINY_MBAC], ["--resume", str(out), "--no-progress"]

    def again():  # the command a user repeats: resume if a checkpoint exists, else start over
        return resume if (out / "checkpoint.pt").exists() else fresh

    # 1. kill -9 at a random moment (seeded) after the run began writing
    proc = subprocess.Popen([sys.executable, "-c", DRIVER, *fresh], env=_env(),
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    while not (out / ".replay-live").exists() and proc.poll() is None:
        time.sleep(0.02)
    time.sleep(random.Random(12).uniform(0.0, 1.5))
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    # 2. then a kill inside each stage of a save, each followed by the repeated command
    for stage in ("in-replay", "after-replay", "in-checkpoint", "after-checkpoint"):
        command = again()  # a fresh run dies at its second save, a resumed one at its first
        killed = _mbac(command, KILL_STAGE=stage, KILL_AT="1" if command is resume else "2")
        assert killed.returncode == -signal.SIGKILL, (stage, killed.stderr[-3000:])
    first = again()
    assert load_checkpoint(out / "checkpoint.pt")["counters"]["updates"] >= 2  # past warm-up
    done = _mbac(first)
    assert done.returncode == 0, done.stderr[-3000:]
    # 3. the same run as without kills: counters, update count, replay and every weight
    want, want_w = _weights(uninterrupted)
    got, got_w = _weights(out)
    assert got["counters"]["updates"] == want["counters"]["updates"]
    assert {k: got["counters"][k] for k in ("decisions", "episodes")} == {
        k: want["counters"][k] for k in ("decisions", "episodes")}
    assert got["replay"]["marker"] == want["replay"]["marker"]
    assert all(torch.equal(got_w[n], want_w[n]) for n in want_w)
    _replay_matches_counters(out)


class Evil:
    """Unpickling this runs a command that leaves a marker file."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return os.system, (f"touch {self.marker}",)


def _damage(path: Path, how: str, marker: Path) -> None:
    data = path.read_bytes() if path.is_file() else b""
    if how == "zero-byte":
        path.write_bytes(b"")
    elif how == "truncated":
        path.write_bytes(data[: len(data) // 2])
    elif how == "garbage":
        path.write_bytes(b"\x00not what it should be\xff" * 7)
    elif how == "flipped":
        path.write_bytes(bytes([data[0] ^ 0xFF]) + data[1:])
    elif how == "hostile-pickle":
        path.write_bytes(pickle.dumps(Evil(marker)))
    elif how == "hostile-torch":
        torch.save({"world_model": Evil(marker)}, path)
    elif how == "deleted":
        shutil.rmtree(path) if path.is_dir() else path.unlink()


def _refused(result, *, mentions: str = "") -> None:
    assert result.returncode == 2, result.stderr[-3000:]
    lines = result.stderr.strip().splitlines()
    assert "Traceback" not in result.stderr and lines[-1].startswith("error:"), result.stderr
    assert mentions in lines[-1], lines[-1]


REPLAY_CASES = [("checkpoint.pt", h) for h in ("zero-byte", "truncated", "garbage",
                                                "hostile-pickle", "hostile-torch")] + [
    ("replay/replay.json", h) for h in ("zero-byte", "garbage")] + [
    ("replay/meta.json", "zero-byte"), ("replay/observation.memmap", "truncated"),
    ("replay/observation.memmap", "zero-byte"), ("replay/action.memmap", "flipped"),
    ("replay", "deleted")]


def test_damaged_or_hostile_run_files_refuse_the_resume_in_one_line_naming_the_path(
        uninterrupted, tmp_path, capsys):
    from mbac_dssm.recipes import train_mbac as mbac

    for i, (where, how) in enumerate(REPLAY_CASES):
        run, marker = tmp_path / f"run{i}", tmp_path / f"ran-code-{i}"
        shutil.copytree(uninterrupted, run)
        ckpt = load_checkpoint(run / "checkpoint.pt")
        _damage(run / where.replace("replay", ckpt["replay"]["folder"], 1), how, marker)
        with pytest.raises(SystemExit) as stop:
            mbac.cli(argv=["--resume", str(run), "--env-steps", "500", "--no-progress"])
        err = capsys.readouterr().err
        assert stop.value.code == 2 and "Traceback" not in err, (where, how, err)
        assert err.strip().splitlines()[-1].startswith("error:") and str(run) in err, err
        assert not marker.exists(), f"{where} ({how}) ran code"


def test_hostile_pickles_beside_replay_and_data_are_never_opened(uninterrupted, tmp_path):
    from mbac_dssm.recipes import train_sequence_model as seq

    marker = tmp_path / "ran-code"
    data = tmp_path / "data"
    collect_dataset("pendulum-state", episodes=4, steps=40, out=data, progress=False)
    for split in ("train", "val"):
        _damage(data / split / "prefetch.pkl", "hostile-pickle", marker)
    seq.cli(["--env", "pendulum-state", "--data", str(data), "--out", str(tmp_path / "s"),
             "--updates", "2", "--val-every", "2", "--batch-size", "2", "--seq-len", "8",
             "--d-z", "3", "--fisher-batches", "1", "--threads", "1", "--no-progress"])
    run = tmp_path / "run"
    shutil.copytree(uninterrupted, run)
    snapshot = run / load_checkpoint(run / "checkpoint.pt")["replay"]["folder"]
    _damage(snapshot / "prefetch.pkl", "hostile-pickle", marker)
    from mbac_dssm.agents.mbac import MBACAgent
    agent = MBACAgent.resume(run)
    assert len(agent.replay) == 120 and not marker.exists()


@pytest.mark.parametrize("where,how", [
    ("dataset.json", "zero-byte"), ("dataset.json", "garbage"),
    ("train/storage/observation.memmap", "truncated"), ("val/storage/step.memmap", "zero-byte"),
    ("train/storage/storage_metadata.json", "zero-byte"), ("train/storage/meta.json", "garbage"),
    ("train/storage/next/reward.memmap", "deleted")])
def test_damaged_dataset_files_stop_before_training_and_are_left_as_they_are(
        where, how, tmp_path, capsys):
    from mbac_dssm.recipes import train_sequence_model as seq

    data = tmp_path / "data"
    collect_dataset("pendulum-state", episodes=4, steps=40, out=data, progress=False)
    _damage(data / where, how, tmp_path / "marker")
    size = (data / where).stat().st_size if (data / where).exists() else None
    with pytest.raises(SystemExit) as stop:
        seq.cli(["--env", "pendulum-state", "--data", str(data), "--out", str(tmp_path / "s"),
                 "--updates", "2", "--no-progress", "--threads", "1"])
    err = capsys.readouterr().err
    assert stop.value.code == 2 and err.startswith("error:") and "Traceback" not in err, err
    assert str(data) in err and len(err.strip().splitlines()) == 1, err
    assert size is None or (data / where).stat().st_size == size  # not grown back to size
    assert not (tmp_path / "s" / "checkpoint.pt").exists()


MBAC_BAD = [
    ("--seq-len", "0"), ("--init-steps", "0"), ("--gamma", "nan"), ("--horizon", "0"),
    ("--batch-size", "0"), ("--batch-size", "-1"), ("--d-z", "0"), ("--threads", "0"),
    ("--threads", "-1"), ("--minutes", "-1"), ("--minutes", "nan"), ("--env-steps", "0"),
    ("--env-steps", "-5"), ("--collect-every", "0"), ("--buffer-size", "30"),
    ("--expl-noise", "-1"), ("--zeta-rec", "nan"), ("--eval-every", "0"),
    ("--checkpoint-every", "0"), ("--k-init", "0"), ("--k-init", "9"), ("--action-repeat", "0"),
    ("--lr-actor", "inf"), ("--lr-actor", "nan"), ("--lr-model", "nan"), ("--lr-critic", "-1"),
    ("--seq-len", "50"), ("--device", "bogus"), ("--device", "cuda:7"), ("--preset", "bogus"),
    ("--logger", "bogus"), ("--warmup-reset", "bogus"), ("--conv-precision", "bogus"),
    ("--collect-reset", "upright"), ("--agent-from", "missing.pt"),
    ("--method", "pt"), ("--init-from", "missing.pt"), ("--reward-balance-share", "0"),
    ("--reward-balance-share", "1")]


@pytest.mark.parametrize("flag,value", MBAC_BAD)
def test_bad_mbac_values_are_refused_in_one_line_before_any_work(flag, value, tmp_path, capsys):
    from mbac_dssm.recipes import train_mbac as mbac

    out = tmp_path / "run"
    with pytest.raises(SystemExit) as stop:
        mbac.cli(argv=[*TINY_MBAC, "--out", str(out), flag, value])
    err = capsys.readouterr().err
    assert stop.value.code == 2 and "Traceback" not in err, err
    assert err.strip().splitlines()[-1].count("error:") == 1
    assert flag in err or value in err, err
    assert not out.exists() or not any(out.iterdir())  # nothing was built or written


def test_bad_run_folders_are_refused_in_one_line(uninterrupted, tmp_path, capsys):
    from mbac_dssm.recipes import train_mbac as mbac
    from mbac_dssm.recipes import train_sequence_model as seq

    a_file = tmp_path / "file"
    a_file.write_text("x")
    seq_run = tmp_path / "seq"
    seq_run.mkdir()
    torch.save({"world_model": {}, "trainer": {}, "config": {}}, seq_run / "checkpoint.pt")
    cases = [(mbac.cli, [*TINY_MBAC, "--out", str(a_file)], "is a file"),
             (mbac.cli, [*TINY_MBAC, "--out", str(a_file / "sub")], "cannot be written"),
             (mbac.cli, [*TINY_MBAC, "--out", str(uninterrupted)], "already holds a run"),
             (mbac.cli, ["--resume", str(tmp_path / "none")], "no checkpoint.pt"),
             (mbac.cli, ["--resume", str(seq_run)], "lacks"),
             (mbac.cli, ["--resume", str(uninterrupted), "--env-steps", "0"], "--env-steps"),
             (seq.cli, ["--resume", str(uninterrupted)], "lacks"),
             (seq.cli, ["--out", str(uninterrupted), "--env", "pendulum-state"],
              "already holds a run")]
    for cli, argv, says in cases:
        with pytest.raises(SystemExit) as stop:
            cli(argv=argv)
        err = capsys.readouterr().err
        assert stop.value.code == 2 and "Traceback" not in err and says in err, (argv, err)
        assert len(err.strip().splitlines()) == 1, err


SEQ_BAD = [("--updates", "0"), ("--updates", "-5"), ("--val-every", "0"), ("--log-every", "0"),
           ("--batch-size", "0"), ("--d-z", "0"), ("--zeta-rec", "nan"), ("--threads", "0"),
           ("--minutes", "-1"), ("--seq-len", "0"), ("--lr-model", "inf"), ("--episodes", "1")]


@pytest.mark.parametrize("flag,value", SEQ_BAD)
def test_bad_sequence_model_values_are_refused_in_one_line_before_any_work(flag, value,
                                                                          tmp_path, capsys):
    from mbac_dssm.recipes import train_sequence_model as seq

    out, data = tmp_path / "run", tmp_path / "data"
    with pytest.raises(SystemExit) as stop:
        seq.cli(["--env", "pendulum-state", "--out", str(out), "--data", str(data), flag, value])
    err = capsys.readouterr().err
    assert stop.value.code == 2 and "Traceback" not in err and flag in err, err
    assert not data.exists() and (not out.exists() or not any(out.iterdir()))


def test_a_diverging_actor_stops_naming_the_update_and_the_last_good_checkpoint(tmp_path):
    out = tmp_path / "nan"
    result = _mbac(["--out", str(out), *TINY_MBAC, "--lr-actor", "1e12", "--lr-critic", "1e12",
                    "--ac-grad-clip", "0"])
    _refused(result, mentions="last good checkpoint")
    assert "update" in result.stderr.splitlines()[-1]
    ckpt, weights = _weights(out)  # what is on disk is finite and resumable
    assert all(torch.isfinite(t).all() for t in weights.values() if t.is_floating_point())
