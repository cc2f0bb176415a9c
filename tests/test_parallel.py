"""Collection and evaluation with several env workers (``--collect-workers``, TorchRL ParallelEnv):
one trajectory per worker a cycle, the same updates per collected decision, a resume that continues
the same run, and evaluation episodes that follow the sequential ones' starts."""
import pytest
import torch

from mbac_dssm.agents.checkpoint import load_checkpoint
from mbac_dssm.agents.mbac import MBACAgent, MBACConfig
from mbac_dssm.agents.presets import mbac_defaults, with_preset
from mbac_dssm.envs import make_env, make_parallel_env
from mbac_dssm.evaluation.rollouts import evaluate_policy

TINY = dict(env="pendulum-state", init_steps=40, warmup_updates=2, traj_len=20, collect_every=3,
            eval_every=10_000, eval_episodes=1, final_episodes=2, checkpoint_every=100,
            batch_size=4, seq_len=8, d_y=4, d_z=3, imagine_starts=16, horizon=3,
            fisher_batches=1, threads=1, progress=False, collect_workers=2)


def _config(**values) -> MBACConfig:
    return with_preset(MBACConfig, mbac_defaults, **{**TINY, **values})


def _pump(td):
    """A fixed policy with rewards to compare: torque along the velocity swings the pole up."""
    return td.set("action", torch.sign(td["physics_state"][..., 1:2]))


def test_parallel_evaluation_gives_a_return_per_episode_and_worker_0_plays_the_sequential_starts():
    single = make_env("pendulum-state", seed=3, max_steps=100)
    workers = make_parallel_env("pendulum-state", 2, seed=3, max_steps=100)
    sequential = evaluate_policy(single, _pump, episodes=2, max_steps=100)
    parallel = evaluate_policy(workers, _pump, episodes=3, max_steps=100)  # 2 rollouts of 2
    workers.close()
    assert set(parallel) == set(sequential) and len(parallel["returns"]) == 3
    # worker 0 is seeded as the single env: its episodes (rollouts 1 and 2) are the sequential
    # ones; worker 1 starts elsewhere
    assert parallel["returns"][0::2] == sequential["returns"]
    assert parallel["returns"][1] != parallel["returns"][0]
    assert sum(sequential["returns"]) > 0  # the comparison is between non-trivial returns


def _cycle(agent: MBACAgent, batches):
    """Lines 4-11 of Algorithm 1 as the recipe runs them: updates, then one collect cycle."""
    while agent.cycle_updates < agent.updates_per_cycle:
        agent.update(train_agent=True)
    rollouts = next(batches)
    agent.add_trajectories(rollouts)
    return rollouts


def test_two_workers_collect_two_different_trajectories_a_cycle_and_a_resume_continues_the_run(
        tmp_path):
    cfg = _config(out=str(tmp_path / "run"))
    torch.manual_seed(cfg.seed)
    agent = MBACAgent(cfg)
    agent.collect_warmup()
    while agent.updates < cfg.warmup_updates:
        agent.update(train_agent=False)
    collector = agent.collector()
    batches = iter(collector)
    first = _cycle(agent, batches)
    assert first.shape == (2, cfg.traj_len)  # one trajectory per worker
    assert not torch.equal(first[0]["physics_state"], first[1]["physics_state"])
    assert agent.counters["episodes"] == 2 + 2 and agent.updates == 2 + 2 * 3
    agent.save()
    second = _cycle(agent, batches)
    weights = agent.state_dict()["agent"]  # with the actor-critic worker's critic taken back
    collector.shutdown(close_env=False)
    agent.close()

    resumed = MBACAgent.resume(tmp_path / "run")
    assert resumed.counters["episodes"] == 4 and len(resumed.replay) == 80
    collector = resumed.collector()
    again = _cycle(resumed, iter(collector))
    collector.shutdown(close_env=False)
    resumed_weights = resumed.state_dict()["agent"]
    resumed.close()
    # the workers' start-state RNGs came back with the checkpoint: the same starts, the same run
    assert torch.equal(again["physics_state"], second["physics_state"])
    assert torch.equal(again["action"], second["action"])
    assert all(torch.equal(v, weights[k]) for k, v in resumed_weights.items())


def test_the_recipe_with_two_workers_keeps_updates_per_collected_decision(tmp_path):
    from mbac_dssm.data import read_memmap_tree
    from mbac_dssm.recipes import train_mbac as mbac

    cfg = _config(out=str(tmp_path / "run"), env_steps=480)  # 160 warm-up + 2 cycles of 2 x 80
    threads = torch.get_num_threads()
    summary = mbac.main(cfg)
    ckpt = load_checkpoint(tmp_path / "run" / "checkpoint.pt")
    counters = ckpt["counters"]
    assert counters["episodes"] == 2 + 2 * 2 and summary["env_steps"] == 480
    collected = counters["decisions"] - cfg.init_steps
    assert counters["updates"] - cfg.warmup_updates == collected * cfg.collect_every / cfg.traj_len
    assert {"eval_return", "random_return"} <= set(summary)
    replay = read_memmap_tree(tmp_path / "run" / ckpt["replay"]["folder"], ckpt["replay"]["len"])
    episodes = replay["observation"].view(-1, cfg.traj_len, 2)
    assert not torch.equal(episodes[2], episodes[3]) and not torch.equal(episodes[4], episodes[5])
    assert cfg.threads == 1 == summary["threads"]  # the workers left --threads alone
    assert torch.get_num_threads() == threads  # and the run gave back the count it found


def test_collect_workers_below_one_are_refused(tmp_path, capsys):
    from mbac_dssm.recipes import train_mbac as mbac

    with pytest.raises(SystemExit) as stop:
        mbac.cli(argv=["--env", "pendulum-state", "--out", str(tmp_path / "run"),
                       "--collect-workers", "0"])
    assert stop.value.code == 2 and "--collect-workers" in capsys.readouterr().err
