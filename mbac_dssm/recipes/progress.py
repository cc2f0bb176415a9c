"""What an MBAC run shows and writes as it goes: its bar, logged rows, evaluations, checkpoints,
and an ETA from what its work costs on this machine.

The bar counts env steps (what papers report) to the run's end: ``--env-steps``, or fewer where
a ``--minutes`` safety cap will end it first. Its ETA is not tqdm's rate of its own refreshes: a
run spends minutes on work that moves no env step (the world model's warm-up updates), and its
updates cost different amounts in each part of the run. :class:`WorkClock` measures each kind of
work as it happens and sums what is left:

* the world-model warm-up updates left, at the recent seconds per warm-up update;
* the collect cycles left (``--collect-every`` updates and one trajectory each), at the main
  loop's own pace once it has run a few cycles in REWO's main phase (an update of the initial
  phase costs more: the pixel stage's reconstructs through the measurement too, and the pace
  is measured anew when the phase ends), and before that at the cost of a world-model
  step in REWO's main phase plus an actor-critic step, timed once on copies of the trainers
  (:meth:`~mbac_dssm.agents.mbac.MBACAgent.time_update_parts`), plus the trajectory's decisions;
* the periodic evaluations left and the final one, at the seconds per evaluated decision.

The rows logged every ``--log-every`` updates carry that ETA (``eta_s``), so a finished run's
log says how well it was told.
"""
from __future__ import annotations

import collections
import math
import time

from tqdm.auto import tqdm

from mbac_dssm.agents.mbac import MBACAgent
from mbac_dssm.recipes.logs import logger_state


class PacedBar(tqdm):
    """A bar whose rate is ``pace`` (env steps per second to the run's end, from its
    :class:`WorkClock`), so that tqdm's ETA, ``(total - n) / rate``, is the clock's; ``0`` shows
    both as '?'."""

    pace = 0.0

    @property
    def format_dict(self):
        return {**super().format_dict, "rate": self.pace}


class WorkClock:
    """Seconds per unit of each kind of an MBAC run's work, measured as it runs, and the seconds
    its work left takes at those costs (:meth:`seconds_left`).

    Args:
        agent: the run.
        clock: the run's clock (seconds, carried across resumes).
        window: the main loop's pace is measured over its last ``window`` collect cycles, the
            warm-up's over its last ``window`` logged updates' worth.
    """

    def __init__(self, agent: MBACAgent, clock, window: int = 20):
        self.agent, self.clock, self.window = agent, clock, window
        self.parts: dict[str, float] = {}
        """seconds of one world-model step (REWO's main phase) and one actor-critic step"""
        self.warmup_update = math.nan
        """recent seconds per world-model warm-up update (measured anew when REWO's initial
        phase ends)"""
        self._warmup_phase: bool | None = None  # REWO's initial phase while it was measured
        self.decision = math.nan
        """seconds per collected decision (env step and acting)"""
        self.eval_decision = math.nan
        """seconds per evaluated decision (the evaluations' own pace)"""
        self._last = None  # (clock, updates) at the last warm-up update
        self._cycles: collections.deque[tuple[float, int]] = collections.deque(maxlen=window + 1)
        self._cycles_phase: bool | None = None  # REWO's initial phase over the cycles measured
        self._eval_seconds = 0.0  # evaluation time so far, kept out of the main loop's pace

    # -- measuring -----------------------------------------------------------------------------
    def time_parts(self) -> None:
        """Time a world-model and an actor-critic step on copies of the trainers (needs replay)."""
        self.parts = self.agent.time_update_parts()

    def warmup_updated(self) -> None:
        now, n = self.clock(), self.agent.updates
        phase = bool(self.agent.rewo.initial_phase)
        if phase != self._warmup_phase:
            self.warmup_update, self._warmup_phase = math.nan, phase
        if self._last is not None and n > self._last[1]:
            seconds = (now - self._last[0]) / (n - self._last[1])
            rate = 2.0 / (self.window + 1)  # an exponential average over ~window updates
            self.warmup_update = (seconds if math.isnan(self.warmup_update)
                                  else (1 - rate) * self.warmup_update + rate * seconds)
        self._last = (now, n)

    def collected(self, seconds: float, decisions: int) -> None:
        """A warm-up trajectory of ``decisions`` took ``seconds`` (random actions: the env's own
        cost, the first guess of a collected decision's)."""
        if decisions:
            self.decision = seconds / decisions

    def cycle_done(self) -> None:
        """A main-loop collect cycle ended (its updates and its trajectory); called once at the
        main loop's start too, where the first cycle's time begins. The cycles of REWO's initial
        phase are dropped from the pace once it ends: its updates cost more than the main
        phase's, which is where the run spends the rest of its cycles."""
        phase = bool(self.agent.rewo.initial_phase)
        if phase != self._cycles_phase:
            self._cycles.clear()
            self._cycles_phase = phase
        self._cycles.append((self.clock() - self._eval_seconds, self.agent.updates))

    def evaluated(self, seconds: float, decisions: int) -> None:
        self._eval_seconds += seconds
        if decisions:
            self.eval_decision = seconds / decisions

    # -- predicting ----------------------------------------------------------------------------
    def cycle_seconds(self) -> float:
        """Seconds of one collect cycle: the main loop's measured pace (over up to ``window``
        cycles), else its parts' costs."""
        agent, cfg = self.agent, self.agent.cfg
        if len(self._cycles) >= 2:
            (t0, _), (t1, _) = self._cycles[0], self._cycles[-1]
            return (t1 - t0) / (len(self._cycles) - 1)
        world_model = self.parts.get("world_model", math.nan)
        if self._warmup_phase is False and not math.isnan(self.warmup_update):
            world_model = self.warmup_update  # measured in REWO's main phase: this run's own
        update = world_model + self.parts.get("actor_critic", math.nan)
        decision = 0.0 if math.isnan(self.decision) else self.decision
        return agent.updates_per_cycle * update + cfg.traj_len * cfg.collect_workers * decision

    def seconds_left(self, env_steps_end: int) -> float:
        """Seconds until a run that ends at ``env_steps_end`` has written its summary (NaN until
        the costs it needs are measured)."""
        agent, cfg = self.agent, self.agent.cfg
        warmup = max(0, cfg.warmup_updates - agent.updates)
        per_warmup = self.warmup_update if not math.isnan(self.warmup_update) else (
            self.parts.get("world_model", math.nan))
        steps_per_cycle = cfg.traj_len * cfg.action_repeat * cfg.collect_workers
        cycles = max(0, math.ceil((env_steps_end - agent.env_steps) / steps_per_cycle))
        every = cfg.eval_every
        evals = max(0, env_steps_end // every - agent.env_steps // every) + (not agent.evals)
        eval_decision = self.eval_decision if not math.isnan(self.eval_decision) else (
            self.decision)  # before the first evaluation: the collected decisions' cost
        eval_decisions = (evals * cfg.eval_episodes * (cfg.traj_len + agent.eval_len)
                          + cfg.final_episodes * (cfg.traj_len + 2 * agent.eval_len))
        return (_cost(warmup, per_warmup) + _cost(cycles, self.cycle_seconds())
                + _cost(eval_decisions, eval_decision))


def _cost(count: int, unit: float) -> float:
    """``count`` units at ``unit`` seconds each (none cost nothing, even at an unknown price)."""
    return count * unit if count else 0.0


class Progress:
    """The run's bar, logged rows every ``log_every`` updates, evaluations every ``eval_every``
    env steps, checkpoints (with the logger's state) every ``checkpoint_every`` updates.

    With ``--minutes`` the bar's total is the env steps the run will reach: ``--env-steps``, or
    fewer where the minutes left, at the main loop's pace, end the run first. The ETA is the
    :class:`WorkClock`'s (warm-up, main loop, evaluations and the final one); before the costs it
    needs are measured it shows '?'. The world model's warm-up updates count up in the postfix.
    """

    def __init__(self, agent: MBACAgent, logger, clock):
        self.agent, self.logger, self.clock = agent, logger, clock
        cfg = agent.cfg
        self.work = WorkClock(agent, clock)
        self.bar = PacedBar(total=cfg.env_steps, initial=agent.env_steps, unit="env step",
                            desc=f"MBAC {cfg.env} {cfg.method}", disable=not cfg.progress)
        self.next_eval = (agent.env_steps // cfg.eval_every + 1) * cfg.eval_every
        self.postfix: dict[str, str] = {}
        self.saved_at = (agent.updates, agent.env_steps) if agent.counters["episodes"] else None
        self._collect_start = self.clock()

    def time_parts(self) -> None:
        """Time the update's parts (:meth:`WorkClock.time_parts`) for the ETA; needs replay."""
        self.work.time_parts()
        self._tell()

    def main_loop(self) -> None:
        """The main loop starts here: its pace is measured from now on."""
        self.work.cycle_done()

    def out_of_time(self) -> str | None:
        """``"minutes"`` once the ``--minutes`` safety cap is spent, else None."""
        minutes = self.agent.cfg.minutes
        return "minutes" if minutes and self.clock() > 60 * minutes else None

    def updated(self, logs: dict) -> None:
        agent, cfg = self.agent, self.agent.cfg
        n = agent.updates
        if n <= cfg.warmup_updates:
            self.work.warmup_updated()
        if n % cfg.log_every == 0 or n == 1:
            eta = self._tell()
            row = {"update": n, "env_steps": agent.env_steps, "wall_s": self.clock(), **logs}
            if math.isfinite(eta):
                row["eta_s"] = eta
            agent.history.append(row)
            for k, v in row.items():
                if isinstance(v, (int, float)) and math.isfinite(v):
                    self.logger.log_scalar(f"train/{k}", v, step=n)
            self.postfix.update(rec=f"{logs['rec']:.3g}",
                                phase="init" if logs["initial_phase"] else "main")
            if n <= cfg.warmup_updates:
                self.postfix["warm-up"] = f"{n}/{cfg.warmup_updates}"
            else:
                self.postfix.pop("warm-up", None)
            self._show()
        if n % cfg.checkpoint_every == 0:
            self.checkpoint()

    def restarted(self, kl_z: float) -> None:
        """The world model's warm-up starts again (``--warmup-restarts``): say why."""
        tqdm.write(f"[warm-up] KL_z {kl_z:.2f} above the base's {self.agent.base_kl_z:.2f}: "
                   f"the latent is not in the base's coordinates; the task's own parts start "
                   f"anew ({len(self.agent.counters['warmup_kl_z'])} of "
                   f"{self.agent.cfg.warmup_restarts} restarts)")

    def checkpoint(self) -> None:
        """Save the run unless the last checkpoint already holds this state."""
        agent = self.agent
        if self.saved_at != (agent.updates, agent.env_steps):
            agent.counters["wall_s"] = self.clock()
            agent.save({"logger": logger_state(self.logger)})
            self.saved_at = (agent.updates, agent.env_steps)

    def collected(self, main_loop: bool = True) -> None:
        """A trajectory (a collect cycle's, or a random warm-up one) is stored."""
        agent = self.agent
        if main_loop:
            self.work.cycle_done()
        else:
            now = self.clock()
            self.work.collected(now - self._collect_start, agent.cfg.traj_len)
            self._collect_start = now
        self.bar.update(agent.env_steps - self.bar.n)
        if agent.env_steps >= self.next_eval and agent.updates > 0:
            self.evaluated()
        self._tell()

    def _end(self) -> int:
        """The env steps the run ends at: ``--env-steps``, or where ``--minutes`` ends it first
        at the main loop's pace (a cycle that starts before the cap runs to its end)."""
        cfg = self.agent.cfg
        end, cycle = cfg.env_steps, self.work.cycle_seconds()
        if cfg.minutes and len(self.work._cycles) >= 2 and cycle > 0:
            steps_per_cycle = cfg.traj_len * cfg.action_repeat * cfg.collect_workers
            left = max(0.0, 60 * cfg.minutes - self.clock())
            end = min(end, self.agent.env_steps + math.ceil(left / cycle) * steps_per_cycle)
        return end

    def _tell(self) -> float:
        """Refresh the bar's total and ETA; the seconds left (NaN while unknown)."""
        end = self._end()
        self.bar.total = end
        eta = self.work.seconds_left(end)
        steps_left = end - self.bar.n
        self.bar.pace = steps_left / eta if math.isfinite(eta) and eta > 0 and steps_left else 0.0
        return eta

    def evaluated(self) -> None:
        agent = self.agent
        agent.counters["wall_s"] = self.clock()
        every = agent.cfg.eval_every
        start = time.perf_counter()
        rows = agent.evaluate_periodic()  # and the --stop-return check where it reaches it
        decisions = sum(r["episodes"] * (agent.cfg.traj_len + agent.eval_len) for r in rows)
        self.work.evaluated(time.perf_counter() - start, decisions)
        for row in rows:
            self.next_eval = (agent.env_steps // every + 1) * every
            for k, v in row.items():
                self.logger.log_scalar(f"eval/{k}", v, step=row["env_steps"])
            self.postfix["ret"] = f"{row['return_standard']:.0f}"
            tqdm.write(f"[eval] env steps {row['env_steps']}: return "
                       f"{row['return_standard']:.1f} over {row['episodes']} episodes (standard "
                       f"{agent.eval_len}-decision episode), {row['return_train_len']:.1f} "
                       f"(training length)")
        self._show()

    def _show(self) -> None:
        minutes = self.agent.cfg.minutes
        if minutes:
            self.postfix["time"] = f"{self.clock() / 60:.1f}/{minutes:g} min"
        self.bar.set_postfix(self.postfix)  # redraws: the bar moves between trajectories too

    def close(self, stopped_by: str | None = None) -> None:
        """End the bar; where the run stopped before its budget, say why (bar, log, console)."""
        agent, cfg = self.agent, self.agent.cfg
        if stopped_by == "minutes":
            note = (f"the --minutes {cfg.minutes:g} safety cap bound at {agent.env_steps} of "
                    f"{cfg.env_steps} env steps: this result depends on the machine's speed")
        elif stopped_by == "stop_return":
            note = (f"learnt: {agent.evals[-1]['return_standard']:.1f} over "
                    f"{agent.evals[-1]['episodes']} episodes reached --stop-return "
                    f"{cfg.stop_return:g} at {agent.env_steps} env steps")
        else:
            note = ""
        self.logger.log_scalar("train/minutes_cap_bound", float(stopped_by == "minutes"),
                               step=agent.updates)
        if note:
            self.bar.total = self.bar.n  # the env steps reached were the run's
            self.postfix["stop"] = "minutes cap bound" if stopped_by == "minutes" else "learnt"
            self._show()
            tqdm.write(f"[stop] {note}")
        self.bar.close()

