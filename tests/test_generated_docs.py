"""Every generated block of the documents is what its results file gives (bench.report writes
them all again): a figure is never typed, and a document left behind its results fails here.
docs/bounds.md, bench.spread's, has its own test (tests/test_bounds_table.py)."""

from __future__ import annotations

import pytest

from bench.report import BLOCKS


@pytest.mark.parametrize("block", BLOCKS, ids=[b.name for b in BLOCKS])
def test_a_generated_block_is_the_one_its_results_give(block):
    assert block.shown() == block.expected()
