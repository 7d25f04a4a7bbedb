"""Shared pytest configuration: the ``slow`` marker for tests that take more than ~20 s."""

from __future__ import annotations


def pytest_configure(config):
    config.addinivalue_line("markers", "slow: takes more than ~20 s; deselect with -m 'not slow'")
