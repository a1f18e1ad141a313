"""Fixtures the touch page's browser tests share (import them into a test module by name)."""

from __future__ import annotations

import pytest

from browser_helpers import PageBridge, chromium
from page_models import nested_ball


@pytest.fixture(scope="module")
def browser():
    """One headless Chromium per test module."""
    with chromium() as launched:
        yield launched


@pytest.fixture(scope="module")
def ball():
    """The nested ball (page_models): a wall around a pool, a vessel stub on top."""
    return nested_ball()


@pytest.fixture
def bridge(ball):
    """A TouchServer + BridgeCore + simulation on the ball (browser_helpers.PageBridge)."""
    with PageBridge(ball, sim=True) as running:
        yield running
