"""Shared test set-up."""

from __future__ import annotations

import os
from collections.abc import Iterator

import pytest
from hypothesis import settings

from lap_common.tools.supervisor import Router, clean_env, router_process

# CI runs the same examples every time (no flaky discoveries in a gate);
# locally hypothesis explores new ones.
settings.register_profile("ci", derandomize=True, print_blob=True)
if os.environ.get("CI"):
    settings.load_profile("ci")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """``slow`` tests run only when asked for (``pytest -m slow``; CI runs both passes)."""
    if config.getoption("markexpr"):
        return
    skip = pytest.mark.skip(reason="slow: run with -m slow")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip)


@pytest.fixture(scope="session")
def router() -> Iterator[Router]:
    """A real ``lap router`` on a free 127.0.0.1 port (multicast off), for the whole run."""
    env = clean_env()
    with router_process(env=env) as r:
        yield r
