"""Running a campaign's runs: joblib processes on this host, or a Dask cluster the user
started (`dask scheduler`, `dask worker`). One cell function serves both. A run that raises,
or whose worker dies, is tried once more; then it is an Outcome with its error, never lost.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

ATTEMPTS = 2  # a run is tried at most this often


@dataclass(frozen=True)
class Task:
    """What a worker needs for one run: its id, the kind, its fields and its folder."""

    id: str
    kind: str
    fields: dict[str, Any]
    run_dir: str


@dataclass(frozen=True)
class Outcome:
    """A run's end: its summary, or the error that ended its last attempt."""

    id: str
    summary: dict[str, Any] | None
    error: str | None
    attempts: int
    seconds: float


def run_cell(kind: str, fields: dict[str, Any], run_dir: str) -> tuple[dict[str, Any], float]:
    """One run, in whichever process runs it: (its summary, its wall time in s). It writes
    log.csv and summary.json in `run_dir` (on a cluster: on the worker's file system)."""
    began = time.monotonic()
    if kind == "run":
        return run_hil(fields, run_dir), time.monotonic() - began
    from rhc_hil.sim_spec import run_simulation
    from rhc_hil.simulate import write_outputs

    from .plan import spec_of

    result = run_simulation(spec_of(fields))
    write_outputs(result, Path(run_dir), figures=False)
    return result.summary, time.monotonic() - began


class RunFailed(RuntimeError):
    """A HIL run that did not complete (not one that completed and missed a bound)."""


def run_hil(fields: dict[str, Any], run_dir: str) -> dict[str, Any]:
    """One HIL run (rhc_hil.run.run) in `run_dir`; its summary. RunFailed names why a run
    did not complete."""
    from rhc_hil.run import run, with_compiled

    from .plan import run_spec_of

    result = run(with_compiled(run_spec_of(fields, run_dir, write_config=True), lambda line: None))
    if result.exit_code == 130:
        raise KeyboardInterrupt
    if result.failures or not result.summary:
        raise RunFailed("; ".join(result.failures) or "the run wrote no summary")
    return result.summary


def one_line(exc: BaseException) -> str:
    """An exception as one line: its class and the first line of its message."""
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0]}" if text else type(exc).__name__


def _guarded(task: Task) -> tuple[str, dict[str, Any] | None, str | None, float]:
    """run_cell that returns its failure instead of raising it (joblib stops a batch at the
    first exception)."""
    began = time.monotonic()
    try:
        summary, seconds = run_cell(task.kind, task.fields, task.run_dir)
        return task.id, summary, None, seconds
    except Exception as exc:  # a failed run is a result of the campaign
        return task.id, None, one_line(exc), time.monotonic() - began


def on_joblib(tasks: Iterable[Task], workers: int) -> Iterator[Outcome]:
    """The runs in `workers` joblib (loky) processes, each outcome as it comes."""
    from joblib import Parallel, delayed
    from joblib.externals.loky.process_executor import TerminatedWorkerError

    pending = {task.id: task for task in tasks}
    attempts = dict.fromkeys(pending, 0)
    while pending:
        for task_id in pending:
            attempts[task_id] += 1
        retry: dict[str, Task] = {}
        died = None
        try:
            with Parallel(n_jobs=workers, return_as="generator_unordered") as parallel:
                for task_id, summary, error, seconds in parallel(delayed(_guarded)(t) for t in list(pending.values())):
                    task = pending.pop(task_id)
                    if error is not None and attempts[task_id] < ATTEMPTS:
                        retry[task_id] = task
                        continue
                    yield Outcome(task_id, summary, error, attempts[task_id], seconds)
        except TerminatedWorkerError as exc:  # a worker died: what it and the others held is run again
            died = one_line(exc)
        for task_id in list(pending):
            if attempts[task_id] >= ATTEMPTS:
                del pending[task_id]
                yield Outcome(task_id, None, f"worker died: {died}", attempts[task_id], 0.0)
        pending.update(retry)


def connect(scheduler: str, timeout_s: float = 10.0):
    """A client of the Dask scheduler at `scheduler` (tcp://HOST:PORT); ConnectionError in one
    line if none answers."""
    from distributed import Client

    try:
        return Client(scheduler, timeout=timeout_s, set_as_default=False)
    except (OSError, TimeoutError) as exc:
        raise ConnectionError(f"no Dask scheduler at {scheduler}: {one_line(exc)}") from None


def on_dask(tasks: Iterable[Task], client) -> Iterator[Outcome]:
    """The runs on the Dask cluster of `client`, each outcome as it comes. A worker that
    dies has its runs moved to the others by the scheduler; a run that raises (or that the
    scheduler gives up on) is submitted once more."""
    from distributed import as_completed

    futures = {}

    def submit(task: Task, attempt: int):
        future = client.submit(run_cell, task.kind, task.fields, task.run_dir, key=f"{task.id}-attempt{attempt}",
                               pure=False)
        futures[future] = (task, attempt)
        return future

    try:
        done = as_completed([submit(task, 1) for task in tasks], loop=client.loop)
        for future in done:
            task, attempt = futures.pop(future)
            try:
                summary, seconds = future.result()
            except Exception as exc:  # the run's own error, or the scheduler's KilledWorker
                if attempt < ATTEMPTS:
                    done.add(submit(task, attempt + 1))
                    continue
                yield Outcome(task.id, None, one_line(exc), attempt, 0.0)
                continue
            yield Outcome(task.id, summary, None, attempt, seconds)
    finally:
        client.cancel(list(futures))


def execute(tasks: list[Task], workers: int, client, report: Callable[[Outcome], None]) -> None:
    """Every task, on the Dask cluster of `client` if one is given, else on joblib; `report`
    hears each outcome."""
    outcomes = on_dask(tasks, client) if client is not None else on_joblib(tasks, workers)
    for outcome in outcomes:
        report(outcome)
