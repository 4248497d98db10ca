"""A campaign as one library call: `run_campaign(campaign, out, ...)` runs what its folder
does not hold yet, writes each row as its run ends and the tables at the end (also when
interrupted), and returns the counts.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from . import heatmap
from .execute import Outcome, Task, connect, execute
from .plan import Campaign, CampaignError
from .results import open_folder, row_of, save_row, summarise, write_tables


@dataclass(frozen=True)
class CampaignResult:
    """What a campaign's call did: runs done, failed, that missed their expect, skipped as
    already done, the heatmap drawn (if any) and the wall time."""

    done: int
    failed: int
    missed: int
    skipped: int
    figure: Path | None
    figure_note: str
    wall_s: float
    interrupted: bool


def default_workers(kind: str = "simulate") -> int:
    """Offline runs: one per core. HIL runs are real time, so half as many: each has a drive
    and a controller that must keep their periods."""
    cores = os.cpu_count() or 1
    return max(1, cores // 2 if kind == "run" else cores)


def run_campaign(campaign: Campaign, out: Path, workers: int | None = None, scheduler: str | None = None,
                 restart: bool = False, on_row: Callable[[dict[str, Any]], None] = lambda row: None,
                 figures: bool = True) -> CampaignResult:
    """Run `campaign` into `out` (rhc_hil.campaign.results' layout), skipping the runs done
    there before; `on_row` hears each run's row as it ends. A KeyboardInterrupt stops the
    runs, and what ended is still written."""
    began = time.monotonic()
    client = connect(scheduler) if scheduler else None  # before anything is written
    try:
        return _run(campaign, out, workers, client, restart, on_row, figures, began)
    finally:
        if client is not None:
            client.close()


def _run(campaign: Campaign, out: Path, workers: int | None, client, restart: bool,
         on_row: Callable[[dict[str, Any]], None], figures: bool, began: float) -> CampaignResult:
    rows = open_folder(out, campaign, restart)
    skipped = len(rows)
    by_id = {run.id: run for run in campaign.runs}
    tasks = [Task(run.id, campaign.kind, run.fields, str(out / "runs" / run.id))
             for run in campaign.runs if run.id not in rows]

    def report(outcome: Outcome) -> None:
        row = row_of(campaign, by_id[outcome.id], outcome)
        save_row(out, row)
        rows[row["id"]] = row
        on_row(row)

    interrupted = False
    try:
        if tasks:
            execute(tasks, workers or default_workers(campaign.kind), client, report)
    except KeyboardInterrupt:
        interrupted = True
    finally:
        write_tables(out, campaign, list(rows.values()))
    figure, note = None, ""
    if figures and rows:
        try:
            figure = heatmap.draw(out, summarise(campaign, list(rows.values())), campaign.swept, campaign.metrics[0])
        except CampaignError as exc:
            note = str(exc)
    done = [r for r in rows.values() if r["status"] == "done"]
    return CampaignResult(done=len(done), failed=len(rows) - len(done), missed=sum(1 for r in done
                          if r["expect_missed"]), skipped=skipped, figure=figure, figure_note=note,
                          wall_s=time.monotonic() - began, interrupted=interrupted)
