"""Every generated block of the documents is what its results file gives (bench.report writes
them all again): a figure is never typed, and a document left behind its results fails here.
docs/bounds.md, bench.spread's, has its own test (tests/test_bounds_table.py)."""

from __future__ import annotations

import json

import pytest

from bench.docblock import read_block
from bench.report import BLOCKS


@pytest.mark.parametrize("bench", BLOCKS, ids=[b.__name__.rsplit(".", 1)[-1] for b in BLOCKS])
def test_a_generated_block_is_the_one_its_results_give(bench):
    shown = read_block(bench.DOC, bench.BEGIN, bench.END)
    assert shown == bench.doc_block(json.loads(bench.RESULTS.read_text())).strip()
