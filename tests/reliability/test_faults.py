"""Faults against the real stack under ``lap up``: kill -9, a lost commander, router restarts."""

from __future__ import annotations

import pytest
import zenoh

from lap_common.bus import keys
from lap_common.bus import messages as m
from lap_common.bus.runtime import request
from lap_common.tools.reliability import SERVICE_NAMES, faults
from lap_common.tools.supervisor import Up

#: kill -9 and router restarts of a whole lap up stack: the slow pass (the owner-death
#: path is also covered by tests/contract and tests/robot)
pytestmark = pytest.mark.slow

#: The issue's bound on reconnection after a router restart, s.
RECONNECT_BOUND_S = 5.0


def test_the_robot_stops_when_the_process_commanding_it_dies(stack: Up) -> None:
    res = faults.owner_loss(stack.endpoint)
    assert res.status == "stopped"
    assert "went away" in res.message
    assert res.executed_s < 0.5 * res.duration_s  # it stopped long before the end
    assert res.stop_latency_s < 2.0


@pytest.mark.parametrize("name", SERVICE_NAMES)
def test_lap_up_restarts_a_service_killed_with_sigkill(
    stack: Up, client: zenoh.Session, name: str
) -> None:
    res = faults.kill_service(client, name)
    assert res.new_pid != res.old_pid
    st = request(client, keys.status(name), None, m.StatusInfo)
    assert st.pid == res.new_pid


def test_no_acknowledged_version_is_lost_when_learning_is_killed_mid_write(
    stack: Up, client: zenoh.Session
) -> None:
    audit = faults.learning_kills(client, kills=2)
    assert audit.acknowledged > 3  # it really was storing versions
    assert audit.lost == 0, audit.problems
    assert audit.consistent, audit.problems


def test_every_service_reconnects_after_a_router_restart(stack: Up) -> None:
    res = faults.restart_router(stack.endpoint)
    assert set(res.reconnect_s) == set(SERVICE_NAMES)
    assert max(res.reconnect_s.values()) <= RECONNECT_BOUND_S, res.reconnect_s
    assert res.state_resumed
