"""Shared fixtures for the test suite."""

from __future__ import annotations

import pytest
from rhc_hil.controller.params import Params, load_params


@pytest.fixture(scope="session")
def params() -> Params:
    """The shipped defaults (Section 5.2 and Eq. 54)."""
    return load_params()
