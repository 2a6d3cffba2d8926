"""Shared pytest configuration."""

from __future__ import annotations

import os

import pytest


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    if os.environ.get("AERO_RT_HARDWARE"):
        return
    skip = pytest.mark.skip(reason="needs a real AERO: set AERO_RT_HARDWARE=1 (and the driver URL)")
    for item in items:
        if "hardware" in item.keywords:
            item.add_marker(skip)
