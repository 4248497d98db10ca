"""Shared fixtures for the test suite."""

from __future__ import annotations

import os

import pytest

from rhc_hil.params import Params, load_params

# Runs started by the tests draw no PNGs (about a second each) unless a test asks with
# --figures; the tests that check the figures do.
os.environ.setdefault("RHC_HIL_FIGURES", "0")


@pytest.fixture(scope="session")
def params() -> Params:
    """The shipped defaults (Section 5.2 and Eq. 54)."""
    return load_params()


def pytest_collection_modifyitems(config, items):
    """RHC_HIL_TESTS_FIRST (comma-separated node ids or their prefixes: a file, a test) runs
    those tests first, in the order collected; bench.mutants names a mutant's likely catchers
    so that a lane stops at its first failure early."""
    first = [t for t in os.environ.get("RHC_HIL_TESTS_FIRST", "").split(",") if t]
    if not first:
        return

    def named(item) -> bool:
        return any(item.nodeid == t or item.nodeid.startswith((t + "::", t + "[")) for t in first)

    items[:] = [i for i in items if named(i)] + [i for i in items if not named(i)]
