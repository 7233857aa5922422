"""The whole stack under ``lap up --library`` (router + every service + the skill library,
supervised), for reliability tests."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from lap_common.bus import keys
from lap_common.bus.zenoh_config import client_config
from lap_common.tools.demo.stack import DEMO_MAX_RATE
from lap_common.tools.supervisor import Up, clean_env, lap_up_process, wait_for_token


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Up]:
    """``lap up --library`` on a free port with its data (the library's releases too) in a
    temporary directory; stopped at the end.

    robot-sim runs fast (``LAP_SIM_FAST=1``) at the demo's rate, as in ``lap demo``.
    """
    workdir: Path = tmp_path_factory.mktemp("lap-up")
    env = clean_env()
    env.update(LAP_SESSION="test-reliability", LAP_SIM_FAST="1",
               LAP_SIM_MAX_RATE=str(DEMO_MAX_RATE))  # fmt: skip
    with lap_up_process(workdir, env=env, args=["--library"]) as up:
        wait_for_token(up.endpoint, keys.alive(keys.LIBRARY), timeout=120, proc=up.proc, env={},
                       cell=keys.LIBRARY)  # fmt: skip
        yield up


@pytest.fixture(scope="module")
def client(stack: Up) -> Iterator[zenoh.Session]:
    """An operator's Zenoh session on the stack's router."""
    session = zenoh.open(client_config([stack.endpoint], env={}))
    try:
        yield session
    finally:
        session.close()  # type: ignore[no-untyped-call]


@pytest.fixture(scope="module")
def library(stack: Up) -> Iterator[zenoh.Session]:
    """A session in the skill library's space (``lap/library``) on the stack's router."""
    session = zenoh.open(client_config([stack.endpoint], env={}, cell=keys.LIBRARY))
    try:
        yield session
    finally:
        session.close()  # type: ignore[no-untyped-call]
