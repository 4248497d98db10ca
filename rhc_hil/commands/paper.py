"""`rhc-hil paper`: every scenario of the paper, a table and figures."""

from __future__ import annotations

import argparse
from pathlib import Path

from rhc_hil.argtypes import add_figures_argument, wants_figures


def register(sub: argparse._SubParsersAction) -> None:
    """The paper run's options."""
    paper = sub.add_parser("paper", help="rerun every scenario of the paper")
    paper.add_argument("--out", default="out/paper")
    paper.add_argument("--config", default=None)
    add_figures_argument(paper)
    paper.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    """Rerun the paper's scenarios and write results.md and figures."""
    from rich.console import Console
    from rich.markdown import Markdown

    from rhc_hil.paper import results_markdown, run_paper
    from rhc_hil.params import load_params

    table = run_paper(load_params(args.config), Path(args.out), figures=wants_figures(args))
    Console().print(Markdown(results_markdown(table)))
    print(f"wrote {Path(args.out) / 'results.md'}")
    return 0
