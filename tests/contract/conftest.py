"""The contract suite's set-up: one driver for the whole run, and its clients.

By default robot-sim is started (``python -m services.robot_sim --fast``) on the shared
test router (``router`` in tests/conftest.py). With ``LAP_CONTRACT_CONNECT=tcp/HOST:PORT``
the suite runs against a driver already serving ``lap/<cell>/robot/*`` there instead (a bridge
to a real iiwa: clear the cell, and keep the enabling switch in hand).
"""

from __future__ import annotations

import itertools
import os
import sys
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import zenoh

from lap_common.bus import keys
from lap_common.bus.zenoh_config import client_config
from lap_common.tools.supervisor import clean_env, spawn, stop, wait_for_token
from tests.contract.driver import (
    CONNECT_ENV,
    OWNER_A,
    OWNER_B,
    Driver,
    OwnerProcess,
    ResultLog,
    StateLog,
)

#: The repository (the owner process runs as ``python -m tests.contract.owner``).
REPO = Path(__file__).resolve().parents[2]
#: robot-sim's speed under the contract suite (``--fast --max-rate``), simulated seconds
#: per wall second. The contract is timed on the robot's clock, but some tests act during
#: a motion (a mode switch, a stop at some progress) by a request that takes wall time:
#: unpaced (~20x) a 10 s path can be over before a request on a loaded machine lands.
ROBOT_SIM_RATE = 8.0


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line(
        "markers",
        "contract: the robot driver contract (docs/robot-driver.md); runs in the default run, "
        f"against robot-sim or the driver at ${CONNECT_ENV}",
    )


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    here = os.path.dirname(__file__)
    for item in items:
        if str(item.path).startswith(here):
            item.add_marker(pytest.mark.contract)


#: (test, figure, value) measured by the tests: printed at the end of the run, not asserted
#: where the contract's bound is on the wall clock (docs/robot-driver.md: timing).
MEASURED: list[tuple[str, str, float]] = []


@pytest.fixture
def measure(request: pytest.FixtureRequest) -> Callable[[str, float], None]:
    """``measure(name, value)``: report a figure with the test (and in the run's summary)."""

    def record(name: str, value: float) -> None:
        request.node.user_properties.append((name, value))
        MEASURED.append((request.node.name, name, value))

    return record


def pytest_terminal_summary(terminalreporter: pytest.TerminalReporter) -> None:
    if MEASURED:
        terminalreporter.section("robot driver contract: measured")
        for test, name, value in MEASURED:
            terminalreporter.write_line(f"{name:>24} {value:10.4g}   ({test})")


@pytest.fixture(scope="session")
def driver_endpoint(
    request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[str]:
    """Where the driver under test is reached: robot-sim started here, or $LAP_CONTRACT_CONNECT."""
    external = os.environ.get(CONNECT_ENV, "").strip()
    if external:
        yield external
        return
    router = request.getfixturevalue("router")
    tmp = tmp_path_factory.mktemp("contract")
    env = clean_env()
    env.update(
        LAP_ZENOH_CONNECT=router.endpoint,
        LAP_SESSION="test-contract",
        LAP_RECORDINGS_DIR=str(tmp / "recordings"),
        LAP_DATA_DIR=str(tmp / "data"),
    )
    proc = spawn([sys.executable, "-m", "services.robot_sim", "--fast", "--max-rate",
                  str(ROBOT_SIM_RATE)], env, log_file=tmp / "robot-sim.log")  # fmt: skip
    try:
        wait_for_token(router.endpoint, keys.alive("robot-sim"), timeout=60.0, proc=proc)
        yield router.endpoint
    finally:
        stop(proc)


@pytest.fixture(scope="session")
def driver(driver_endpoint: str) -> Iterator[Driver]:
    """A client session on the driver with the state and result streams collected, holding
    the owners' liveliness tokens (:data:`OWNER_A`, :data:`OWNER_B`)."""
    session = zenoh.open(client_config([driver_endpoint], env={}))
    tokens = [session.liveliness().declare_token(keys.alive(o)) for o in (OWNER_A, OWNER_B)]
    states, results = StateLog(session), ResultLog(session)
    try:
        for owner in (OWNER_A, OWNER_B):
            wait_for_token(driver_endpoint, keys.alive(owner))
        external = bool(os.environ.get(CONNECT_ENV, "").strip())
        d = Driver(session, driver_endpoint, states, results, external)
        d.states.latest()  # the stream flows
        yield d
    finally:
        states.close()
        results.close()
        for t in tokens:
            t.undeclare()
        session.close()


@pytest.fixture(autouse=True)
def idle_driver(request: pytest.FixtureRequest) -> Iterator[None]:
    """Every test of the driver starts and ends with the robot still, in position mode."""
    if "driver" not in request.fixturenames:
        yield None
        return
    driver: Driver = request.getfixturevalue("driver")
    driver.idle()
    try:
        yield None
    finally:
        driver.idle()
        assert not driver.states.undecodable, driver.states.undecodable[:3]
        assert not driver.results.undecodable, driver.results.undecodable[:3]


_owners = itertools.count(1)


@pytest.fixture
def owner_process(driver: Driver) -> Iterator[OwnerProcess]:
    name = f"contract-owner-{os.getpid()}-{next(_owners)}"
    env = clean_env()
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(REPO), env.get("PYTHONPATH")) if p)
    proc = spawn([sys.executable, "-m", "tests.contract.owner", driver.endpoint, name], env)
    try:
        wait_for_token(driver.endpoint, keys.alive(name), timeout=60.0, proc=proc)
        yield OwnerProcess(name, proc)
    finally:
        stop(proc)
