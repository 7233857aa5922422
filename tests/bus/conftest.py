"""Fixtures: a real ``lap router`` subprocess on a free port (multicast off), Zenoh configs."""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from lap_common.bus.zenoh_config import client_config
from lap_common.tools.supervisor import Router

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture
def cfg(router: Router) -> zenoh.Config:
    return client_config([router.endpoint], env={})


@pytest.fixture
def session(router: Router) -> Iterator[zenoh.Session]:
    s = zenoh.open(client_config([router.endpoint], env={}))
    try:
        yield s
    finally:
        s.close()


@pytest.fixture
def clean_env(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> Path:
    for k in list(os.environ):
        if k.startswith(("LAP_", "ZENOH_")):
            monkeypatch.delenv(k)
    monkeypatch.setenv("LAP_RECORDINGS_DIR", str(tmp_path / "recordings"))
    monkeypatch.setenv("LAP_DATA_DIR", str(tmp_path / "data"))
    return tmp_path
