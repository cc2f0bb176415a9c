"""Does a pendulum MBAC run's critic value the swing-up? V(z) and actions along its episodes.

    python -m mbac_dssm.diagnostics critic_values runs/mbac-heavy --episodes 3
    python -m mbac_dssm.diagnostics critic_values runs/mbac-heavy --episodes 0 \\
        --upright 0 3 -3 6 10 20
    python -m mbac_dssm.diagnostics critic_values runs/mbac-heavy --episodes 0 --upright 0 \
        --imagine-hold 60 --base runs/curriculum/state/checkpoint.pt

Plays the run's deterministic policy (the filter and the actor, the evaluation's episodes) from
DMC's start, then the same number of episodes under a pump that reads the simulator's state and
pushes with the swing, a = sign(ω) (the filter still runs, so V(z) is the critic's value of the
posterior it would act on; ``--no-pump``: the policy's episodes only). Per episode it prints
its return, the decision from which the pole stays within DMC's 8° of upright (the swing-up
time) and how often it entered that band (1: caught at the first pass), then every 10th
decision's cos θ (θ = 0 upright),
ω, the action taken, the actor's action, V(z) and the reward over the next 10 decisions; then,
pooled, V(z) and the mean |action| in bands of the pendulum's energy E = cos θ + ω²/(2 ω₀²)
(ω₀² = g / l of DMC's pendulum; E = 1 is just enough to reach the top). A critic that values the
swing-up rises with E below 1; a flat V at low E with actions near 0 is a policy stuck at the
bottom. ``--upright DEG ...`` also plays one standard episode per angle from rest at that angle
from upright (the simulator set after DMC's reset): does the policy hold the pole it is given?
``--imagine-hold H`` then imagines H steps from the first such episode's held posteriors, with
the actor's and the transition's noise each on or off (the run's imagined env,
``LatentImaginationEnv``): does imagination keep the hold?
``--imagine-vs-real H`` imagines H steps from every posterior of the policy's episodes with the
deterministic actor (the one that acted) and sets the imagined reward beside the real reward of
the episode's next H decisions, in the same energy bands: where is imagination optimistic?
(Beside them the reward model read on the real posteriors: how much of it is the reward's.)
With ``--base`` it also compares the mean |ω| over those H decisions, real against what the
base's decoder reads from the imagined latents, and from the transition rolled open loop with
the actions taken (policy and pump episodes): is the learnt pole as fast as the real one?
Works for state and pixel runs (the truth comes from ``"physics_state"``, which every env of the
package carries). Reads ``checkpoint.pt`` only (the run folder is copied first).
"""
from __future__ import annotations

import math

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from mbac_dssm.agents.mbac import MBACAgent
from mbac_dssm.agents.online_filter import acting_policy
from mbac_dssm.agents.transfer import world_model_of
from mbac_dssm.diagnostics.common import diagnostic_parser, evaluation_episodes, resumed_copy
from mbac_dssm.evaluation.reference import (UPRIGHT_COS, pendulum_energy, swing_up_time,
                                            top_entries)
from mbac_dssm.evaluation.rollouts import play_episodes

ENERGY_BANDS = ((-1.5, -0.5), (-0.5, 0.0), (0.0, 0.5), (0.5, 1.0), (1.0, 1.5), (1.5, 100.0))


class EnergyPump(TensorDictModuleBase):
    """Replaces the actor's action by sign(ω) of the simulator's state (a = +1 at rest); keeps
    the actor's under ``"actor_action"``. in_keys: ``"physics_state"``, ``"action"``; out_keys:
    ``"action"``, ``"actor_action"``."""

    def __init__(self):
        super().__init__()
        self.in_keys = ["physics_state", "action"]
        self.out_keys = ["action", "actor_action"]

    def forward(self, tensordict):
        action = tensordict.get("action")
        omega = tensordict.get("physics_state")[..., 1:2]
        tensordict.set("actor_action", action.clone())
        tensordict.set("action", torch.where(omega >= 0, 1.0, -1.0).to(action.dtype)
                       .expand_as(action))
        return tensordict


def bands(e: torch.Tensor):
    """``(label, mask)`` for each of :data:`ENERGY_BANDS` over the energies ``e``."""
    for low, high in ENERGY_BANDS:
        yield f"[{low:+.1f}, {high:+.1f})", (e >= low) & (e < high)


class StillUntilFiltered(TensorDictModuleBase):
    """Action 0 for the first ``k - 1`` decisions after a reset, while the filter's z is still
    the initial network's guess from too few frames (``"filter_t"`` < k − 1); the actor's action
    from then on. in_keys: ``"filter_t"``, ``"action"``; out_keys: ``"action"``."""

    def __init__(self, k_init: int):
        super().__init__()
        self.k_init = k_init
        self.in_keys = ["filter_t", "action"]
        self.out_keys = ["action"]

    def forward(self, tensordict):
        action = tensordict.get("action")
        early = (tensordict.get("filter_t") < self.k_init - 1).reshape(*action.shape[:-1], 1)
        tensordict.set("action", torch.where(early, torch.zeros_like(action), action))
        return tensordict


def hold_from_rest(agent: MBACAgent, angles, seed: int) -> list:
    """One standard episode of the deterministic policy from rest at each angle from upright:
    its return, the decisions with the pole within DMC's 8° and the first one outside. For the
    first k − 1 decisions the pole is held still at the start (the simulator set back after each
    step) and the actions are 0 (:class:`StillUntilFiltered`): before k frames the filter cannot
    know the pole is at rest, and 0.16 s of falling from 3° already puts the heavy pendulum past
    what its motor recovers from (a saturated PD controller on the true state holds it from 3°
    at rest, not after those two decisions)."""
    k = agent.world_model.config.k_init
    policy = acting_policy(agent.world_model, agent.agent.actor, agent.obs_key,
                           StillUntilFiltered(k))
    sim = agent._sims()["eval_env"]
    dmc_reset, dmc_step, start = sim.reset, sim.step, {}

    def place():
        with sim.physics.reset_context():
            sim.physics.named.data.qpos["hinge"] = start["theta"]
            sim.physics.named.data.qvel["hinge"] = 0.0

    def reset(mode=None):
        dmc_reset(mode)  # DMC's start and its RNG draws, then the state asked for
        place()
        start["pinned"] = k - 1

    def step(action):
        reward = dmc_step(action)
        if start["pinned"] > 0:  # still at the start while the filter reads its frames
            start["pinned"] -= 1
            place()
        return reward

    sim.reset, sim.step = reset, step
    episodes = []
    try:
        torch.manual_seed(seed)
        for deg in angles:
            start["theta"] = math.radians(deg)
            td, = play_episodes(agent.eval_env, policy, episodes=1, max_steps=agent.eval_len)
            episodes.append(td)
            up = torch.cos(td["physics_state"][:, 0]) > UPRIGHT_COS
            off = int((~up).nonzero()[0]) if not up.all() else up.numel()
            action = [f"{float(a):+.2f}" for a in td["action"][:6, 0]]
            print(f"from rest {deg:+5.1f}° off upright: return "
                  f"{float(td['next', 'reward'].sum()):6.1f}, within 8° {int(up.sum())} of "
                  f"{up.numel()} decisions, first outside at {off}; actions {' '.join(action)}")
    finally:
        sim.reset, sim.step = dmc_reset, dmc_step
    return episodes


class Under(TensorDictModuleBase):
    """``module`` under the exploration type ``mode``, whatever the caller's: an actor that
    takes its mean beside a transition that draws. Keys: ``module``'s."""

    def __init__(self, module: TensorDictModuleBase, mode: ExplorationType):
        super().__init__()
        self.module, self.mode = module, mode
        self.in_keys, self.out_keys = module.in_keys, module.out_keys

    def forward(self, tensordict):
        with set_exploration_type(self.mode):
            return self.module(tensordict)


def imagine(agent: MBACAgent, z: torch.Tensor, horizon: int, actor_type: ExplorationType,
            step_type: ExplorationType) -> TensorDictBase:
    """``horizon`` imagined steps ``[N, horizon]`` from latents ``z`` ``[N, d_z]`` in the run's
    :class:`~mbac_dssm.agents.imagined_env.LatentImaginationEnv`: its actor under
    ``actor_type`` and its transition under ``step_type`` (a draw under ``RANDOM``, the mean
    otherwise, whatever the run's ``--imagine-transition``: the env's ``transition_mean`` is
    off while it rolls and set back after)."""
    env = agent.imagined
    run_mean, env.transition_mean = env.transition_mean, False
    torch.manual_seed(0)
    try:
        with torch.no_grad(), set_exploration_type(step_type):
            return env.rollout(horizon, policy=Under(agent.agent.actor, actor_type),
                               auto_reset=False, tensordict=env.reset(
                                   TensorDict(z=z.clone(), batch_size=[z.shape[0]])))
    finally:
        env.transition_mean = run_mean


def imagined_reward(traj: TensorDictBase) -> torch.Tensor:
    """The rewards ``[N, H]`` of an :func:`imagine` trajectory."""
    return traj["next", "reward"].squeeze(-1)


@torch.no_grad()
def decoded_speed(base, z: torch.Tensor, dt: float) -> torch.Tensor:
    """The mean |ω| (rad/s) ``[N]`` that ``base``'s decoder reads from the latents ``z``
    ``[N, H + 1, d_z]``, ``dt`` seconds apart: the mean |wrapped angle step| over ``dt``."""
    x = base.decode(z)
    step = torch.atan2(x[..., 1], x[..., 0]).diff(dim=1)
    step = torch.remainder(step + math.pi, 2 * math.pi) - math.pi
    return step.abs().mean(-1) / dt


def imagined_hold(agent: MBACAgent, episode, horizon: int, base=None) -> None:
    """From the posterior z of the decisions where ``episode`` (a real one) has the pole within
    8° (after its first 20), imagine ``horizon`` steps under the actor and the transition, each
    drawing or taking its mean, and print the imagined reward per step early and late, V(z) of
    the held states against holding forever, and, with ``base`` (a state-pendulum world model
    whose z the run shares, e.g. the curriculum's state stage), the mean |angle| its decoder
    reads from the imagined z every 5 steps. A hold that the real env keeps and imagination
    loses is one that the critic cannot value."""
    held = torch.cos(episode["physics_state"][:, 0]) > UPRIGHT_COS
    held[:20] = False
    z = episode["z"][held]
    if not z.shape[0]:
        print("imagined hold: the real episode held no decision after its 20th")
        return
    cfg = agent.cfg

    def angle(zz):
        x = base.decode(zz)
        return float(torch.rad2deg(torch.atan2(x[..., 1], x[..., 0])).abs().mean())

    with torch.no_grad():
        value = agent.agent.critic(TensorDict(z=z.clone(), batch_size=[z.shape[0]]))
        print(f"imagined hold from {z.shape[0]} held posteriors: V(z) "
              f"{float(value.get('state_value').mean()):.1f} (holding forever: "
              f"{cfg.action_repeat / (1 - cfg.gamma):.0f})")
        late = max(0, horizon - 15)
        for actor_type in (ExplorationType.RANDOM, ExplorationType.DETERMINISTIC):
            for step_type in (ExplorationType.RANDOM, ExplorationType.DETERMINISTIC):
                traj = imagine(agent, z, horizon, actor_type, step_type)
                r = imagined_reward(traj)
                angles = [] if base is None else [f"{angle(zz):.1f}"
                                                  for zz in traj["z"][:, ::5].unbind(1)]
                print(f"  actor {'draws' if actor_type is ExplorationType.RANDOM else 'mean '}, "
                      f"transition {'draws' if step_type is ExplorationType.RANDOM else 'mean '}"
                      f": reward per step {float(r[:, :15].mean()):.2f} (steps 0-15), "
                      f"{float(r[:, late:].mean()):.2f} (steps {late}-{horizon})"
                      + (f"; |angle|° every 5 steps {' '.join(angles)}" if angles else ""))


def imagined_against_real(agent: MBACAgent, episodes, horizon: int, base=None) -> None:
    """From each posterior z_t of the real ``episodes`` (the deterministic policy's, t ≥ 20 and
    H decisions before the end), imagine ``horizon`` steps under the deterministic actor, the
    transition drawing and taking its mean, and print
    per energy band of the real state at t the mean imagined reward over the H steps beside the
    real reward of decisions t … t + H − 1 of the same episode (the same policy acting on the
    filter's posteriors), and the reward model read on the real posteriors and actions of those
    decisions: the model's closed-loop bias where the critic learns its values, and how much of
    it is the reward model's alone. With ``base`` (see :func:`imagined_hold`) also the mean
    |ω| over the window, the real one against the one the base's decoder reads from the
    imagined (mean) latents: an imagined pole slower than the real one lingers at the top."""
    skip = 20
    kept = [td for td in episodes if td.shape[0] > skip + horizon]
    if not kept:
        print(f"imagine-vs-real: episodes shorter than {skip + horizon} decisions")
        return
    starts = [td[skip:td.shape[0] - horizon] for td in kept]

    def windows(per_decision):  # the mean over decisions t … t + H − 1, for each start t
        return per_decision.unfold(0, horizon, 1)[skip:-1].mean(-1)

    real = torch.cat([windows(td["next", "reward"].squeeze(-1)) for td in kept])
    with torch.no_grad():  # the reward model on the real posteriors and actions
        modelled = torch.cat([windows(agent.agent.reward_model(
            TensorDict(z=td["z"], action=td["action"], batch_size=td.batch_size))
            .get("reward").squeeze(-1)) for td in kept])
    e = torch.cat([pendulum_energy(td["physics_state"]) for td in starts])
    z = torch.cat([td["z"] for td in starts])
    det, rnd = ExplorationType.DETERMINISTIC, ExplorationType.RANDOM
    trajs = {name: imagine(agent, z, horizon, det, step)
             for name, step in (("draws", rnd), ("mean", det))}
    imagined = {name: imagined_reward(traj).mean(-1) for name, traj in trajs.items()}
    speed = None
    if base is not None:  # |ω| over the window: the real one against the imagined (mean) one
        mean = trajs["mean"]  # z_0 … z_H
        zs = torch.cat([mean["z"], mean["next", "z"][:, -1:]], 1)
        dt = agent.cfg.action_repeat * 0.02  # DMC pendulum's control step
        speed = (torch.cat([windows(td["physics_state"][:, 1].abs()) for td in kept]),
                 decoded_speed(base, zs, dt))
    print(f"imagined against real reward per decision over {horizon} decisions, from "
          f"{z.shape[0]} posteriors")
    print("energy E           n   real  r(real z)  imagined draws  imagined mean"
          + ("  |ω| real  |ω| imagined" if speed else ""))
    for label, m in bands(e):
        if m.any():
            print(f"{label}  {int(m.sum()):6d} {float(real[m].mean()):6.2f}  "
                  f"{float(modelled[m].mean()):9.2f}  "
                  f"{float(imagined['draws'][m].mean()):14.2f}  "
                  f"{float(imagined['mean'][m].mean()):13.2f}"
                  + (f"  {float(speed[0][m].mean()):8.2f}  {float(speed[1][m].mean()):12.2f}"
                     if speed else ""))


def open_loop_speed(agent: MBACAgent, episodes, horizon: int, base) -> None:
    """Per energy band of the real state at t, the real mean |ω| over decisions t … t + H − 1
    of ``episodes`` against the one the ``base``'s decoder reads from the transition's mean
    rolled open loop from the posterior z_t with the actions taken: the learnt dynamics' speed
    at that energy, whatever policy played (the pump's episodes reach every energy)."""
    wm, dt = agent.world_model, agent.cfg.action_repeat * 0.02  # DMC pendulum's control step
    real, modelled, e = [], [], []
    with torch.no_grad():
        for td in episodes:
            n = td.shape[0] - horizon
            if n <= 20:
                continue
            z, u = td["z"][20:n], td["action"]
            plans = torch.stack([u[t:t + horizon] for t in range(20, n)])
            zs = torch.cat([z.unsqueeze(1), wm.rollout(z, plans)], 1)
            modelled.append(decoded_speed(base, zs, dt))
            omega = td["physics_state"][:, 1].abs()
            real.append(torch.stack([omega[t:t + horizon].mean() for t in range(20, n)]))
            e.append(pendulum_energy(td["physics_state"][20:n]))
    if not real:
        return
    real, modelled, e = torch.cat(real), torch.cat(modelled), torch.cat(e)
    print(f"open loop with the actions taken, {horizon} decisions: mean |ω| (rad/s)")
    print("energy E           n  real  transition")
    for label, m in bands(e):
        if m.any():
            print(f"{label}  {int(m.sum()):6d} {float(real[m].mean()):5.2f}"
                  f"  {float(modelled[m].mean()):10.2f}")


@torch.no_grad()
def pool(agent: MBACAgent, name: str, episodes, every: int) -> list[torch.Tensor]:
    """Print each of the ``episodes`` that policy ``name`` played (its return, swing-up time and
    entries into the 8° band, then every ``every``-th decision's state, action, the actor's
    action, V(z) and the reward over the next ``every`` decisions), and the swing-up times over
    them; return, pooled over the episodes, the energy, V(z) and the actor's |action| of every
    decision."""
    rows, times, entries = [], [], []
    for i, td in enumerate(episodes):
        value = agent.agent.critic(td.select("z").clone()).get("state_value").squeeze(-1)
        state, reward = td["physics_state"], td["next", "reward"].squeeze(-1)
        action = td["action"].squeeze(-1)
        actor = td.get("actor_action", td["action"]).squeeze(-1)
        times.append(swing_up_time(td["next", "physics_state"]))
        entries.append(top_entries(td["next", "physics_state"]))
        print(f"{name}, episode {i}: start {math.degrees(float(state[0, 0])):.0f}°, "
              f"return {float(reward.sum()):.1f}, within 8° for good from decision "
              f"{times[-1]} of {reward.shape[0]}, entered the 8° band "
              f"{entries[-1]} time(s)")
        for s in range(0, reward.shape[0], every):
            print(f"  {s:3d}: cos θ {math.cos(float(state[s, 0])):+.2f}  "
                  f"ω {float(state[s, 1]):+5.1f}  a {float(action[s]):+.2f}  "
                  f"actor {float(actor[s]):+.2f}  V {float(value[s]):7.1f}  "
                  f"reward {float(reward[s:s + every].sum()):4.1f}")
        rows.append((pendulum_energy(state), value, actor.abs()))
    if times:
        print(f"{name}: within 8° for good from decision {sum(times) / len(times):.0f} "
              f"[{min(times)}, {max(times)}] (mean [min, max]); entries into the band "
              f"{sum(entries) / len(entries):.1f} (a catch at the first pass: 1)")
    return [torch.cat(x) for x in zip(*rows)]


def main(argv: list[str] | None = None) -> None:
    parser = diagnostic_parser(__name__, __doc__)
    parser.add_argument("run", help="an MBAC run folder on a pendulum task (state or pixels)")
    parser.add_argument("--episodes", type=int, default=3)
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--no-pump", action="store_true",
                        help="play the policy's episodes only, not the pump's")
    parser.add_argument("--every", type=int, default=10, help="decisions between printed rows")
    parser.add_argument("--upright", type=float, nargs="*", default=(),
                        help="angles (degrees from upright) to start still at, one episode each")
    parser.add_argument("--imagine-hold", type=int, default=0, metavar="H",
                        help="with --upright: imagine H steps from the first episode's held z")
    parser.add_argument("--imagine-vs-real", type=int, default=0, metavar="H",
                        help="imagine H steps from every posterior of the policy's episodes "
                        "and compare with the real reward of the next H decisions")
    parser.add_argument("--base", help="state-pendulum checkpoint whose decoder reads the "
                        "imagined z's angle (the run's z in its coordinates)")
    args = parser.parse_args(argv)
    if args.imagine_hold and not args.upright:
        parser.error("--imagine-hold imagines from an --upright episode: give --upright too")
    with resumed_copy(args.run) as agent:
        if not agent.cfg.env.startswith("pendulum"):
            raise SystemExit(f"error: critic_values reads a pendulum's state, not {agent.cfg.env}")
        pump = acting_policy(agent.world_model, agent.agent.actor, agent.obs_key, EnergyPump())
        if args.upright:
            episodes = hold_from_rest(agent, args.upright, args.seed)
            if args.imagine_hold:
                base = world_model_of(args.base)[0] if args.base else None
                imagined_hold(agent, episodes[0], args.imagine_hold, base)
        policies = {"policy": agent.policy, **({} if args.no_pump else {"pump": pump})}
        played = {name: evaluation_episodes(agent, policy, args.episodes, args.seed)
                  for name, policy in policies.items()}
        pooled = {name: pool(agent, name, episodes, args.every)
                  for name, episodes in played.items()}
        if args.imagine_vs_real and args.episodes:
            base = world_model_of(args.base)[0] if args.base else None
            imagined_against_real(agent, played["policy"], args.imagine_vs_real, base)
            if base is not None:
                open_loop_speed(agent, played["policy"] + played.get("pump", []),
                                args.imagine_vs_real, base)
    if not args.episodes:
        return
    print("energy E        " + "".join(f"{name + ' n':>10} {'V(z)':>6}  {'|actor|':>7}"
                                        for name in pooled))
    for per_run in zip(*(bands(e) for e, _, _ in pooled.values())):
        line = f"{per_run[0][0]}  "
        for (_, m), (_, value, actor) in zip(per_run, pooled.values()):
            line += (f"{int(m.sum()):10d} {float(value[m].mean()):6.1f}  "
                     f"{float(actor[m].mean()):7.2f}" if m.any() else f"{0:10d} {'–':>6}  {'–':>7}")
        print(line)


if __name__ == "__main__":
    main()
