"""Every generated block of the documents is what its results file gives: a figure is never
typed, and a document left behind its results fails here."""

from __future__ import annotations

import json

import pytest

from bench import campaign_speedup, mutants, repeat
from bench.docblock import read_block


@pytest.mark.parametrize("bench", [campaign_speedup, mutants, repeat], ids=["campaign_speedup", "mutants", "repeat"])
def test_a_generated_block_is_the_one_its_results_give(bench):
    shown = read_block(bench.DOC, bench.BEGIN, bench.END)
    assert shown == bench.doc_block(json.loads(bench.RESULTS.read_text())).strip()
