"""Shared fixtures for the test suite."""

from __future__ import annotations

import os

import pytest
from rhc_hil.controller.params import Params, load_params

# Runs started by the tests draw no PNGs (about a second each) unless a test asks with
# --figures; the tests that check the figures do.
os.environ.setdefault("RHC_HIL_FIGURES", "0")


@pytest.fixture(scope="session")
def params() -> Params:
    """The shipped defaults (Section 5.2 and Eq. 54)."""
    return load_params()
