"""The sequence-model recipe end to end on tiny data, its checks, and a learning test."""
import json
import math

import pytest
import torch
from tensordict import TensorDict

from mbac_dssm.agents.checkpoint import load_checkpoint
from mbac_dssm.agents.transfer import TransferMismatchError
from mbac_dssm.agents.world_model_training import NonFiniteLossError, WorldModelTrainer
from mbac_dssm.data import collect_dataset
from mbac_dssm.modules import MultiLevelDVBF, WorldModelConfig
from mbac_dssm.objectives import REWO, DVBFLoss, world_model_param_groups

from mbac_dssm.agents.presets import sequence_model_defaults, with_preset  # noqa: E402
from mbac_dssm.cli import ConfigError  # noqa: E402
from mbac_dssm.recipes import train_sequence_model as seq  # noqa: E402


def config(**values) -> seq.Config:
    """The recipe's config for ``values``, the rest from the env's preset (as the CLI does)."""
    return with_preset(seq.Config, sequence_model_defaults, **values)

SMALL = dict(batch_size=8, seq_len=10, val_every=5, log_every=1, fisher_batches=1,
             progress=False, threads=1)


@pytest.fixture(scope="module")
def tiny_state_data(tmp_path_factory):
    out = tmp_path_factory.mktemp("d") / "pend"
    collect_dataset("pendulum-state", episodes=12, steps=40, out=out, seed=0, progress=False)
    return out


@pytest.fixture(scope="module")
def base_run(tiny_state_data, tmp_path_factory):
    out = tmp_path_factory.mktemp("r") / "base"
    summary = seq.main(config(env="pendulum-state", data=str(tiny_state_data), out=str(out),
                                  updates=10, d_z=3, **SMALL))
    return out, summary


def test_recipe_writes_summary_checkpoint_fisher_and_pictures(base_run):
    out, summary = base_run
    for key in ("mse30", "mse30_naive", "nll", "kl_z", "probe_r2", "updates", "wall_s"):
        assert key in summary
    assert set(summary["probe_r2"]) == {"angle", "velocity"} and summary["updates"] == 10
    assert json.loads((out / "summary.json").read_text())["mse30"] == summary["mse30"]
    ckpt = load_checkpoint(out / "checkpoint.pt")  # weights_only=True
    assert {"world_model", "trainer", "config", "psi_star", "fisher"} <= set(ckpt)
    assert set(ckpt["fisher"]) == {n for n in ckpt["world_model"] if n.split(".")[0] in
                                   ("z_encoder", "transition", "initial_net")}
    assert "rewo" in ckpt["trainer"] and "_initial_phase" in ckpt["trainer"]["rewo"]
    for name in ("reconstructions.png", "latent_manifold.png", "training_curves.png",
                 "validation_curves.png"):
        assert (out / name).stat().st_size > 5000
    assert list((out / "logs").rglob("*.csv"))  # TorchRL's CSV logger
    # draws in REWO's initial phase unless asked
    assert ckpt["config"]["initial_phase_means"] is False
    assert not config(env="pendulum-pixels", preset="cpu").initial_phase_means
    assert config(env="pendulum-pixels", preset="cpu", initial_phase_means=True
                  ).initial_phase_means


def test_transfer_with_other_latent_sizes_stops_before_training_naming_them(base_run, tmp_path):
    out, _ = base_run
    cart = tmp_path / "cart"
    collect_dataset("cartpole-state", episodes=4, steps=40, out=cart, progress=False)
    with pytest.raises(TransferMismatchError, match="d_z: base 3 vs target 4"):
        seq.main(config(env="cartpole-state", data=str(cart), out=str(tmp_path / "t"),
                            updates=5, d_z=4, method="bu", init_from=str(out / "checkpoint.pt"),
                            **SMALL))
    assert not (tmp_path / "t" / "checkpoint.pt").exists()


def test_bu_transfer_loads_psi_and_keeps_it_close(base_run, tmp_path):
    out, _ = base_run
    cart = tmp_path / "cart"
    collect_dataset("cartpole-state", episodes=4, steps=40, out=cart, progress=False)
    summary = seq.main(config(env="cartpole-state", data=str(cart), out=str(tmp_path / "t"),
                                  updates=6, d_z=3, method="bu",
                                  init_from=str(out / "checkpoint.pt"), **SMALL))
    assert summary["method"] == "bu"
    base = load_checkpoint(out / "checkpoint.pt")
    target = load_checkpoint(tmp_path / "t" / "checkpoint.pt")
    moved = max((target["world_model"][n] - base["world_model"][n]).abs().max().item()
                for n in base["psi_star"])
    assert 0 < moved < 0.05  # loaded, then nudged with a scaled-down learning rate
    assert "curriculum" in target["trainer"]


def test_method_without_base_and_unknown_env_are_refused(tmp_path):
    with pytest.raises(ConfigError, match="needs --init-from"):
        seq.main(config(env="pendulum-state", method="pt", out=str(tmp_path)))
    with pytest.raises(SystemExit) as stop:  # the parser knows the choices
        seq.cli(["--env", "acrobot", "--out", str(tmp_path)])
    assert stop.value.code == 2


def test_a_nan_loss_stops_training_with_a_message_and_leaves_weights_alone():
    wm = MultiLevelDVBF(WorldModelConfig(obs_shape=(2,)))
    trainer = WorldModelTrainer(DVBFLoss(wm, REWO(-2.0)),
                                torch.optim.Adam(world_model_param_groups(wm, 1e-3)))
    before = {n: p.detach().clone() for n, p in wm.named_parameters()}
    x = torch.randn(2, 6, 2)
    x[0, 3, 1] = math.nan
    with pytest.raises(NonFiniteLossError, match="NaN"):
        trainer.step(TensorDict(observation=x, action=torch.rand(2, 6, 1), batch_size=[2, 6]))
    assert all(torch.equal(p, before[n]) for n, p in wm.named_parameters())


@pytest.mark.slow
def test_pendulum_state_model_learns_the_hidden_velocity_in_2000_updates(tmp_path):
    """A real (small) training run: the linear probe must find the velocity the model inferred,
    and open-loop prediction must beat the naive predictor clearly. Bounded by updates, not
    minutes (about one on two idle cores): a busy machine must not change what is learnt.
    2,000 updates, not 1,500: at 1,500 the probe sat at its bar on one CPU kind (another ISA sums
    floats in another order, so the run differs), well above it at 2,000 (docs/results.md)."""
    data = tmp_path / "pend"
    collect_dataset("pendulum-state", episodes=300, steps=50, out=data, seed=0, progress=False)
    summary = seq.main(config(env="pendulum-state", data=str(data), out=str(tmp_path / "r"),
                                  updates=2000, batch_size=32, seq_len=32,
                                  val_every=10_000, log_every=100, fisher_batches=1,
                                  progress=False, ma_rate=0.95))
    assert summary["updates"] == 2000 and summary["probe_r2"]["velocity"] > 0.5, summary
    assert summary["mse30"] < 0.5 * summary["mse30_naive"], summary


def test_compare_transfer_runs_three_methods_on_one_dataset_and_reports(base_run, tmp_path):
    from mbac_dssm.recipes import compare_transfer as compare

    out, _ = base_run
    cart = tmp_path / "cart"
    collect_dataset("cartpole-state", episodes=4, steps=40, out=cart, progress=False)
    summary = compare.main(compare.Config(base=str(out / "checkpoint.pt"), env="cartpole-state",
                                          seeds=1, updates=6, val_every=2, data=str(cart),
                                          out=str(tmp_path / "cmp"), threads=1, progress=False))
    assert set(summary["methods"]) == {"scratch", "pt", "bu"}
    for method, row in summary["methods"].items():
        assert len(row["initial_phase_ended_at"]) == 1 and row["updates"] == 6
        runs_cfg = load_checkpoint(tmp_path / "cmp" / f"{method}-s0" / "checkpoint.pt")["config"]
        assert runs_cfg["data"] == str(cart) and runs_cfg["d_z"] == 3  # same data, base's d_z
    assert summary["methods"]["scratch"]["updates_to_scratch_final_mse30"][0] is not None
    assert (tmp_path / "cmp" / "curves.png").stat().st_size > 10_000
    report = (tmp_path / "cmp" / "compare.md").read_text()
    assert "| bu |" in report and "## REWO's initial phase" in report
    phase = summary["initial_phase"]
    assert set(phase["sooner_than_scratch"]) == {"pt", "bu"}
    for method, row in summary["methods"].items():
        end = row["initial_phase_ended_at"][0]
        assert phase["updates_to_leave"][method]["iqm"] == (end if end >= 0 else 6)
        assert phase["never_left"][method] == (end < 0)


def test_the_initial_phase_estimates_count_a_run_that_never_left_at_its_budget():
    from mbac_dssm.recipes.compare_transfer import initial_phase_intervals

    est = initial_phase_intervals({"scratch": [700, 720, -1], "pt": [600, 610, 620],
                                   "bu": [700, 720, 1000]}, 1000, reps=200)
    # scratch's never-ended run counts at the budget, 1000: the same runs as bu's
    assert est["updates_to_leave"]["scratch"] == est["updates_to_leave"]["bu"]
    assert est["updates_to_leave"]["pt"]["iqm"] == pytest.approx(610.0)
    assert est["never_left"] == {"scratch": 1, "pt": 0, "bu": 0}
    assert est["sooner_than_scratch"]["pt"]["probability"] == pytest.approx(1.0)  # every pair
    assert est["sooner_than_scratch"]["bu"]["probability"] == pytest.approx(0.5)  # all ties, halves
    lo, hi = est["updates_to_leave"]["pt"]["ci"]
    assert 600 <= lo <= 610 <= hi <= 620


def test_a_killed_run_resumes_to_the_same_weights_and_a_used_out_is_refused(tiny_state_data,
                                                                             tmp_path,
                                                                             monkeypatch,
                                                                             die_at_second_save):
    values = dict(env="pendulum-state", data=str(tiny_state_data), updates=10, d_z=3, **SMALL)
    whole = seq.main(config(out=str(tmp_path / "whole"), **values))
    die_at_second_save(seq)  # the checkpoint at update 5 survives
    with pytest.raises(KeyboardInterrupt):
        seq.main(config(out=str(tmp_path / "cut"), **values))
    monkeypatch.undo()
    assert load_checkpoint(tmp_path / "cut" / "checkpoint.pt")["updates"] == 5
    with pytest.raises(ConfigError, match="already holds a run"):  # the same command again
        seq.main(config(out=str(tmp_path / "cut"), **values))
    resumed = seq.main(seq.Resume(str(tmp_path / "cut"), progress=False))
    a = load_checkpoint(tmp_path / "whole" / "checkpoint.pt")
    b = load_checkpoint(tmp_path / "cut" / "checkpoint.pt")
    assert resumed["updates"] == whole["updates"] == 10
    assert all(torch.equal(a["world_model"][n], b["world_model"][n]) for n in a["world_model"])
    assert [r["update"] for r in b["history"]] == [r["update"] for r in a["history"]]
    assert torch.equal(a["trainer"]["rewo"]["rec.ma"], b["trainer"]["rewo"]["rec.ma"])
