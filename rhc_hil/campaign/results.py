"""A campaign's folder: one row per run (DIR/runs/<id>/row.json as each ends), then
results.csv and results.parquet (one row per run), summary.csv (per cell: median, min and
max over its repeats) and the heatmaps.
"""

from __future__ import annotations

import csv
import json
import math
import shutil
import statistics
from pathlib import Path
from typing import Any

from rhc_hil.verdict import check, parse_expectations

from .execute import Outcome
from .plan import Campaign, CampaignError, Run

STATE = "campaign.json"
OUTPUTS = ("results.csv", "results.parquet", "summary.csv")


def check_folder(out: Path, campaign: Campaign, restart: bool) -> None:
    """CampaignError if `out` holds another campaign file's runs and `restart` is not given."""
    state = out / STATE
    if state.exists() and not restart:
        try:
            held = json.loads(state.read_text())
        except (OSError, ValueError):
            raise CampaignError(f"{state} is unreadable: give --restart to begin the campaign there") from None
        if held.get("fingerprint") != campaign.fingerprint:
            raise CampaignError(f"{out} holds the runs of another campaign file ({held.get('name')}, "
                                f"{held.get('fingerprint')}): give --restart to begin this one there")
    elif out.exists() and not out.is_dir():
        raise CampaignError(f"--out {out} is a file, not a folder")


def open_folder(out: Path, campaign: Campaign, restart: bool) -> dict[str, dict]:
    """Make `out` the campaign's folder; the rows of the runs already done there (a rerun
    skips them). A folder of another campaign file is refused unless `restart`."""
    check_folder(out, campaign, restart)
    state = out / STATE
    if state.exists():
        if restart:
            shutil.rmtree(out / "runs", ignore_errors=True)
            for path in [*(out / name for name in OUTPUTS), *out.glob("heatmap-*.png")]:
                path.unlink(missing_ok=True)
    out.mkdir(parents=True, exist_ok=True)
    state.write_text(json.dumps({"name": campaign.name, "fingerprint": campaign.fingerprint, "kind": campaign.kind,
                                 "runs": len(campaign.runs), "file": campaign.data}, indent=1) + "\n")
    done = {}
    for run in campaign.runs:
        path = out / "runs" / run.id / "row.json"
        if path.exists():
            row = json.loads(path.read_text())
            if row.get("status") == "done":
                done[run.id] = row
    return done


def _cell_value(value: Any) -> Any:
    """A field's value as a table holds it: lists as JSON text."""
    return json.dumps(value) if isinstance(value, list | tuple | dict) else value


def row_of(campaign: Campaign, run: Run, outcome: Outcome) -> dict[str, Any]:
    """The run's row: id, cell, repeat, status, error, the swept fields, the metrics and the
    bounds it missed."""
    row: dict[str, Any] = {"id": run.id, "cell": run.cell, "repeat": run.repeat,
                           "status": "done" if outcome.summary is not None else "failed",
                           "error": outcome.error or "", "attempts": outcome.attempts,
                           "seconds": round(outcome.seconds, 3)}
    row.update({key: _cell_value(run.fields.get(key)) for key in campaign.swept})
    summary = outcome.summary or {}
    for metric in campaign.metrics:
        value = summary.get(metric)
        row[metric] = float(value) if isinstance(value, int | float) and not isinstance(value, bool) else None
    missed = check(parse_expectations(campaign.expect), summary) if campaign.expect and outcome.summary else []
    row["expect_missed"] = "; ".join(missed)
    return row


def save_row(out: Path, row: dict[str, Any]) -> None:
    """The run's row in its own folder, as it ends."""
    folder = out / "runs" / row["id"]
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "row.json").write_text(json.dumps(row) + "\n")


def write_tables(out: Path, campaign: Campaign, rows: list[dict[str, Any]]) -> None:
    """results.csv, results.parquet and summary.csv, from every row (in the runs' order)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    order = {run.id: i for i, run in enumerate(campaign.runs)}
    rows = sorted(rows, key=lambda r: order[r["id"]])
    _write_csv(out / "results.csv", rows)
    if rows:
        pq.write_table(pa.Table.from_pylist(rows), out / "results.parquet")
    _write_csv(out / "summary.csv", summarise(campaign, rows))


def summarise(campaign: Campaign, rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per cell: its swept fields, runs done and failed, and each metric's median, min and
    max over the runs done."""
    cells: dict[int, list[dict[str, Any]]] = {}
    for row in rows:
        cells.setdefault(row["cell"], []).append(row)
    table = []
    for cell, members in sorted(cells.items()):
        done = [r for r in members if r["status"] == "done"]
        entry = {"cell": cell, **{key: members[0][key] for key in campaign.swept}, "done": len(done),
                 "failed": len(members) - len(done), "expect_missed": sum(1 for r in done if r["expect_missed"])}
        for metric in campaign.metrics:
            values = [r[metric] for r in done if r[metric] is not None and math.isfinite(r[metric])]
            entry[f"{metric}_median"] = statistics.median(values) if values else None
            entry[f"{metric}_min"] = min(values) if values else None
            entry[f"{metric}_max"] = max(values) if values else None
        table.append(entry)
    return table


def _write_csv(path: Path, rows: list[dict[str, Any]]) -> None:
    columns = list(rows[0]) if rows else ["id"]
    with path.open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=columns)
        writer.writeheader()
        for row in rows:
            writer.writerow({k: "" if v is None else f"{v:.9g}" if isinstance(v, float) else v
                             for k, v in row.items()})


def read_rows(out: Path) -> list[dict[str, Any]]:
    """Every row a campaign's folder holds (DIR/runs/*/row.json)."""
    return [json.loads(p.read_text()) for p in sorted((out / "runs").glob("*/row.json"))]
