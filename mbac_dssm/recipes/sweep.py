"""``sweep``: the runs of a comparison, launched on this machine or on a Ray cluster.

A comparison is a sweep: every (method, seed) is one :class:`Run`, a command line with its run
folder and the CPUs and GPUs it needs. :func:`run_sweep` launches every run that has not finished
(no ``summary.json`` in its folder yet) on one of two backends:

* ``local``: ``jobs`` subprocesses at a time from a thread pool (Ray is not imported);
* ``ray``: one Ray task per run, declared with the run's ``num_cpus`` / ``num_gpus`` so that Ray
  packs runs onto the cluster's nodes; the task runs the same command (in the working directory
  of the sweep, with the GPUs Ray assigned it, none when it declares none). The run folders are
  then on a path every node shares, as are the files the commands read (a base checkpoint,
  data).

Either way a run's output goes to ``<run>/run.log`` (the command line first), a tqdm bar counts
finished runs, and a failed run ends the sweep, once every other run has ended, with one
``error:`` line naming each failed run and its log. Whether a run starts afresh or resumes is the
command's business: the recipe that builds it looks for a checkpoint.

Example::

    >>> import sys, tempfile
    >>> out = tempfile.mkdtemp()
    >>> runs = [Run(f"s{s}", (sys.executable, "-c", f"print({s})"), f"{out}/s{s}") for s in (0, 1)]
    >>> [r.name for r in run_sweep(runs, "local", jobs=2, progress=False)]
    ['s0', 's1']
"""
from __future__ import annotations

import dataclasses
import os
import shlex
import subprocess
from concurrent.futures import ThreadPoolExecutor, as_completed
from pathlib import Path
from typing import Iterator, Literal, Mapping, Sequence

from tqdm.auto import tqdm

Backend = Literal["local", "ray"]

FINISHED = "summary.json"
"""the file a run writes last: its folder holds a finished run"""


@dataclasses.dataclass
class SweepConfig:
    """The flags of a recipe that launches a sweep (its config subclasses this)."""

    backend: Backend = "local"
    """where runs go: local (--jobs processes on this machine) or ray (one Ray task per run,
    packed by --cpus-per-run / --gpus-per-run)"""
    address: str | None = None
    """Ray cluster for --backend ray: auto (the cluster this machine belongs to) or
    ray://host:port (default: a new Ray instance on this machine)"""
    jobs: int = 1
    """runs at the same time with --backend local, each in its own process"""
    cpus_per_run: int = 1
    """CPUs every run declares to Ray (and its threads with --backend ray)"""
    gpus_per_run: float = 0.0
    """GPUs every run declares to Ray (a fraction shares one GPU; with 0 a run sees no GPU)"""

    def threads_per_run(self, threads: int | None) -> int:
        """CPU threads of every run: ``threads`` when given, else the CPUs declared to Ray, or the
        machine's cores shared by the local jobs."""
        if threads:
            return threads
        if self.backend == "ray":
            return max(1, self.cpus_per_run)
        return max(1, (os.cpu_count() or 1) // max(1, self.jobs))


@dataclasses.dataclass(frozen=True)
class Run:
    """One run of a sweep: what to run, where it writes, what it needs."""

    name: str
    """the run's name in the progress bar and in errors (e.g. ``bu-s0``)"""
    command: tuple[str, ...]
    """its command line (fresh or resumed: the recipe that builds it decides)"""
    folder: str
    """its run folder: ``run.log``, and ``summary.json`` once it has finished"""
    cpus: float = 1
    """CPUs it declares to Ray"""
    gpus: float = 0
    """GPUs it declares to Ray"""
    cwd: str = dataclasses.field(default_factory=os.getcwd)
    """where the command runs (relative paths in it resolve there; on a cluster, a shared path)"""

    @property
    def log(self) -> Path:
        return Path(self.folder) / "run.log"

    @property
    def finished(self) -> bool:
        return (Path(self.folder) / FINISHED).is_file()


def launch(run: Run, env: Mapping[str, str] | None = None) -> int:
    """Run ``run.command`` to its end (with ``env`` over this process' environment), its output
    appended to ``run.log``; its exit code."""
    Path(run.folder).mkdir(parents=True, exist_ok=True)
    with open(run.log, "a") as log:
        log.write("$ " + shlex.join(run.command) + "\n")
        log.flush()
        return subprocess.run(list(run.command), stdout=log, stderr=subprocess.STDOUT,
                              cwd=run.cwd, env={**os.environ, **(env or {})}).returncode


def check_backend(backend: str) -> None:
    """Refuse an unknown backend, and ``ray`` where Ray is not installed, before any work."""
    if backend not in ("local", "ray"):
        raise SystemExit(f"error: unknown backend {backend!r}; choose local or ray")
    if backend == "ray":
        _ray()


def run_sweep(runs: Sequence[Run], backend: Backend = "local", *, jobs: int = 1,
              address: str | None = None, desc: str = "runs", progress: bool = True
              ) -> list[Run]:
    """Launch the runs of ``runs`` that have not finished and wait for them; the launched runs.

    Args:
        runs: the sweep; a run whose folder holds ``summary.json`` is reused, not launched.
        backend: ``local`` (``jobs`` subprocesses at a time) or ``ray`` (one task per run with
            its ``cpus`` / ``gpus``; ``jobs`` is not used, Ray packs by resources).
        jobs: runs at the same time with the local backend.
        address: the Ray cluster (``auto``, ``ray://host:port``); None starts a local instance
            unless Ray is already initialised in this process (then that one is used).
        desc: the progress bar's label.
        progress: show the progress bar.

    Raises:
        SystemExit: ``error: runs failed: ...`` naming every failed run and its log.
    """
    check_backend(backend)
    todo = [r for r in runs if not r.finished]
    ended = (_local_ends(todo, jobs) if backend == "local" else _ray_ends(todo, address))
    failed = []
    with tqdm(total=len(todo), desc=desc, unit="run", disable=not progress) as bar:
        for run, code in ended:
            bar.update(1)
            if code != 0:
                why = f"exit {code}" if isinstance(code, int) else code
                failed.append(f"{run.name} ({why}, see {run.log})")
    if failed:
        raise SystemExit("error: runs failed: " + ", ".join(failed))
    return todo


def _local_ends(runs: Sequence[Run], jobs: int) -> Iterator[tuple[Run, int]]:
    """``(run, exit code)`` as runs end, ``jobs`` subprocesses at a time."""
    if not runs:
        return
    with ThreadPoolExecutor(max_workers=max(1, jobs)) as pool:
        futures = {pool.submit(launch, run): run for run in runs}
        for done in as_completed(futures):
            yield futures[done], done.result()


def _ray_ends(runs: Sequence[Run], address: str | None) -> Iterator[tuple[Run, int | str]]:
    """``(run, exit code or Ray's error)`` as runs end, one Ray task per run."""
    if not runs:
        return
    ray = _ray()
    started = not ray.is_initialized()
    if started:
        try:
            ray.init(address=address, **({} if address else {"include_dashboard": False}))
        except ConnectionError as error:
            raise SystemExit(f"error: no Ray cluster at --address {address}: {error}") from None
    try:
        # no retries: a task that Ray restarted would run a fresh command on a half-written run
        task = ray.remote(max_retries=0)(launch)
        # Ray gives a task that declares GPUs their CUDA_VISIBLE_DEVICES but leaves every GPU
        # visible to one that declares none: such a run must not pick a GPU ("auto" device)
        pending = {task.options(num_cpus=run.cpus, num_gpus=run.gpus).remote(
            run, None if run.gpus else {"CUDA_VISIBLE_DEVICES": ""}): run for run in runs}
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            for ref in done:
                try:
                    code = ray.get(ref)
                except ray.exceptions.RayError as error:  # the task, not the command, failed
                    code = f"Ray: {type(error).__name__}: {(str(error).splitlines() or [''])[0]}"
                yield pending.pop(ref), code
    finally:
        if started:
            ray.shutdown()


def _ray():
    """The ``ray`` module, or the error that says how to install it."""
    try:
        import ray
    except ImportError:
        raise SystemExit("error: --backend ray needs Ray: pip install '.[ray]' "
                         "(or pip install 'mbac_dssm[ray]')") from None
    return ray
