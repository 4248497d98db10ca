"""`rhc-hil campaign`: many runs over a grid or seeded draws, on joblib here or on a Dask
cluster; `--plot DIR` draws a finished campaign's heatmap again."""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

from rhc_hil.argtypes import UsageError, positive_count, wants_figures

SCHEDULER = re.compile(r"^(tcp|tls|inproc|ucx)://[^\s/]+(:\d+)?$")


def scheduler_address(text: str) -> str:
    """argparse type: a Dask scheduler's address, tcp://HOST:PORT."""
    if not SCHEDULER.match(text):
        raise argparse.ArgumentTypeError(f"expected a Dask scheduler address like tcp://127.0.0.1:8786, got {text!r}")
    return text


def register(sub: argparse._SubParsersAction) -> None:
    """The campaign's options."""
    parser = sub.add_parser("campaign", help="many runs over a grid or seeded draws (joblib here, or a Dask cluster)")
    parser.add_argument("file", nargs="?", help="the campaign file (TOML; see docs/campaigns.md)")
    parser.add_argument("--out", default=None, help="the campaign's folder (default: out/campaign/<file's name>)")
    parser.add_argument("--workers", type=positive_count, default=None,
                        help="joblib processes on this host (default: one per core; HIL runs, one per 2 cores)")
    parser.add_argument("--scheduler", type=scheduler_address, default=None, metavar="tcp://HOST:PORT",
                        help="run on the Dask cluster of this scheduler (`dask scheduler`, `dask worker`)")
    parser.add_argument("--restart", action="store_true",
                        help="begin again in a folder that holds another campaign file's runs")
    parser.add_argument("--figures", action=argparse.BooleanOptionalAction, default=None,
                        help="draw the heatmap at the end (default: yes, unless RHC_HIL_FIGURES=0)")
    parser.add_argument("--plot", default=None, metavar="DIR", help="draw DIR's heatmap again, and run nothing")
    parser.add_argument("--schema", action="store_true", help="print the campaign file's JSON Schema, and run nothing")
    parser.add_argument("--x", default=None, help="with --plot: the swept field across")
    parser.add_argument("--y", default=None, help="with --plot: the swept field up")
    parser.add_argument("--metric", default=None, help="with --plot: the metric drawn (default: the file's first)")
    parser.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    """Check the file, run what its folder lacks, report; exit 1 if any run failed or
    missed its expect."""
    from rhc_hil.campaign.plan import CampaignError, load_campaign

    if args.schema:
        from rhc_hil.campaign.plan import CAMPAIGN_SCHEMA

        print(json.dumps(CAMPAIGN_SCHEMA, indent=2))
        return 0
    try:
        if args.plot is not None:
            return replot(Path(args.plot), args.x, args.y, args.metric)
        if args.file is None:
            raise UsageError("give a campaign file, or --plot DIR")
        if args.workers is not None and args.scheduler:
            raise UsageError("--workers sets joblib's processes here; with --scheduler the cluster's workers run")
        campaign = load_campaign(args.file)
        out = Path(args.out or Path("out/campaign") / Path(args.file).stem)
        return run(campaign, out, args.workers, args.scheduler, args.restart, wants_figures(args))
    except CampaignError as exc:
        raise UsageError(str(exc)) from None


def run(campaign, out: Path, workers: int | None, scheduler: str | None, restart: bool, figures: bool) -> int:
    """The campaign under a progress bar; its counts and where its tables are."""
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    from rhc_hil.campaign.orchestrate import default_workers, run_campaign
    from rhc_hil.campaign.results import check_folder

    check_folder(out, campaign, restart)  # before anything is said or run
    console = Console(stderr=True)
    count = workers or default_workers(campaign.kind)
    where = f"the Dask cluster at {scheduler}" if scheduler else f"{count} joblib workers"
    what = "HIL" if campaign.kind == "run" else "offline"
    console.print(f"campaign {campaign.name}: {len(campaign.runs)} {what} runs "
                  f"({len(campaign.runs) // campaign.repeats} cells x {campaign.repeats}) on {where}, into {out}")
    columns = [TextColumn("[progress.description]{task.description}"), BarColumn(), MofNCompleteColumn(),
               TextColumn("{task.fields[failed]} failed"), TimeRemainingColumn()]
    with Progress(*columns, console=console, transient=True) as progress:
        task = progress.add_task("runs", total=len(campaign.runs), failed=0)
        failed = 0

        def on_row(row: dict) -> None:
            nonlocal failed
            failed += row["status"] != "done"
            progress.update(task, advance=1, failed=failed)

        try:
            result = run_campaign(campaign, out, workers, scheduler, restart, on_row, figures)
        except ConnectionError as exc:
            raise UsageError(str(exc)) from None
        progress.update(task, completed=result.done + result.failed)
    console.print(f"{result.done} done ({result.skipped} of them before), {result.failed} failed, "
                  f"{result.missed} missed their expect, in {result.wall_s:.0f} s: "
                  f"{out / 'results.csv'}, {out / 'summary.csv'}")
    if result.figure:
        console.print(f"figure: {result.figure}")
    elif result.figure_note:
        console.print(f"no heatmap: {result.figure_note}")
    if result.interrupted:
        console.print("interrupted: the runs that ended are written; run it again to go on")
        return 130
    if result.failed:
        for row in _failed_rows(out):
            print(f"rhc-hil campaign: run {row['id']} failed after {row['attempts']} attempts: {row['error']}",
                  file=sys.stderr)
    return 1 if result.failed or result.missed else 0


def _failed_rows(out: Path) -> list[dict]:
    from rhc_hil.campaign.results import read_rows

    return [row for row in read_rows(out) if row["status"] != "done"]


def replot(out: Path, x: str | None, y: str | None, metric: str | None) -> int:
    """Draw the heatmap of the campaign in `out` again; print its path."""
    from rhc_hil.campaign import heatmap
    from rhc_hil.campaign.plan import campaign_from
    from rhc_hil.campaign.results import STATE, read_rows, summarise

    state = out / STATE
    if not state.exists():
        raise UsageError(f"{out} holds no campaign ({STATE} is missing)")
    held = json.loads(state.read_text())
    campaign = campaign_from(held["file"], source=str(state), name=held.get("name", out.name))
    if metric is not None and metric not in campaign.metrics:
        raise UsageError(f"--metric {metric}: not a metric of this campaign ({', '.join(campaign.metrics)})")
    rows = read_rows(out)
    if not rows:
        raise UsageError(f"{out} holds no finished run")
    print(heatmap.draw(out, summarise(campaign, rows), campaign.swept, metric or campaign.metrics[0], x, y))
    return 0
