"""The tests' bounds from bench.spread: each one is what its scenario's own runs say, and
docs/bounds.md is the table generated from them."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from bench import spread
from tests.bounds import MAX_MARGIN, MIN_RUNS, SPREAD_RESULTS, scenario_bound

RESULTS = json.loads(SPREAD_RESULTS.read_text())


def test_each_bound_is_a_margin_of_at_most_3x_over_its_own_scenario_s_worst_of_10_runs():
    for key, entry in RESULTS["bounds"].items():
        scenario = RESULTS["scenarios"][entry["scenario"]]
        values = [run[entry["figure"]] for run in scenario["runs"] if run.get(entry["figure"]) is not None]
        assert len(values) >= MIN_RUNS and entry["runs"] == len(values), key
        assert not any("error" in run for run in scenario["runs"]), key  # every run completed
        assert entry["worst"] == max(values) and 0 < entry["margin"] <= MAX_MARGIN, key
        assert entry["bound"] == pytest.approx(entry["margin"] * max(values), rel=1e-12), key
        unit = 1.0 if entry["figure"].endswith("_s") else 1e-3
        assert scenario_bound(entry["scenario"], entry["figure"]) == pytest.approx(entry["bound"] * unit)


def test_every_bound_bench_spread_names_was_measured_with_the_scenario_as_it_stands():
    assert set(RESULTS["bounds"]) == {f"{s}/{f}" for s, f in spread.BOUNDS}
    for (scenario, figure), (margin, _) in spread.BOUNDS.items():  # as written, and as bench.spread states it
        assert RESULTS["bounds"][f"{scenario}/{figure}"]["margin"] == margin <= MAX_MARGIN, (scenario, figure)
    for scenario in {s for s, _ in spread.BOUNDS}:
        delay_s, options = spread.SCENARIOS[scenario]
        assert RESULTS["scenarios"][scenario]["options"] == options, scenario
        assert RESULTS["scenarios"][scenario]["injected_delay_s"] == delay_s, scenario


def test_a_bound_with_no_runs_behind_it_is_an_error_not_a_default():
    with pytest.raises(KeyError):
        scenario_bound("clean", "no_such_figure_mm")


def test_the_table_in_the_docs_is_generated_from_the_results():
    doc = Path(__file__).resolve().parents[1] / "docs" / "bounds.md"
    assert doc.read_text() == spread.bounds_table(RESULTS), "stale: run python -m bench.spread --table"
