"""Issue 17, V5: idle unauthenticated TCP connections must not lock logins out.

The attack as reported: 300 idle TCP connections to the secure router, renewed every
8 s, made 9 of 9 authenticated connects fail over 30 s. Here the same 300 connections
(renewed every 8 s, and any the router closes reopened within 0.5 s) are held against
a real ``lap router --secure`` on 127.0.0.1 while operators log in; every login must
work. With Zenoh's default ``transport/unicast/accept_pending`` (100) none does.
"""

from __future__ import annotations

import resource
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from lap_common.bus.zenoh_config import zenohd_config
from lap_common.tools.reliability import logins as lg

#: The reported attack.
IDLE_CONNECTIONS = 300
#: Logins tried while the flood runs, one every LOGIN_INTERVAL_S: together longer than
#: one renewal of the flood (8 s).
LOGINS = 6
LOGIN_INTERVAL_S = 1.5
#: A login's own patience: generous (a loaded machine), far below a locked-out router's
#: "never".
LOGIN_TIMEOUT_S = 10.0


@pytest.fixture(scope="module")
def router(tmp_path_factory: pytest.TempPathFactory) -> Iterator[lg.SecureRouter]:
    with lg.secure_router(tmp_path_factory.mktemp("v5")) as r:
        yield r


def test_the_router_bounds_pending_handshakes_above_the_attack() -> None:
    limits = lg.router_limits()
    assert limits["accept_pending"] > 2 * IDLE_CONNECTIONS
    assert limits["accept_timeout"] > 0
    # zenohd (compose.secure.yaml) gets the same bounds
    unicast = zenohd_config("/run/lap-secrets/users.txt")["transport"]["unicast"]
    assert {k: unicast[k] for k in limits} == limits


def test_idle_unauthenticated_connections_do_not_lock_operators_out(
    router: lg.SecureRouter,
) -> None:
    soft, _ = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft < IDLE_CONNECTIONS + 200:
        pytest.skip(f"open-files limit {soft} too low to mount the attack")
    with lg.idle_flood("127.0.0.1", router.port, IDLE_CONNECTIONS) as flood:
        assert flood.open_now == IDLE_CONNECTIONS, flood.errors
        got = lg.logins(
            router.endpoint,
            router.env(),
            LOGINS,
            interval_s=LOGIN_INTERVAL_S,
            timeout_s=LOGIN_TIMEOUT_S,
        )
        # the flood renews every connection (8 s): one more login after that
        deadline = time.monotonic() + 60.0
        while flood.opened < 2 * IDLE_CONNECTIONS and time.monotonic() < deadline:
            time.sleep(0.2)
        renewed = flood.opened >= 2 * IDLE_CONNECTIONS
        after = lg.logins(router.endpoint, router.env(), 1, timeout_s=LOGIN_TIMEOUT_S)
        held = flood.open_now
    assert got.succeeded == LOGINS, got.errors
    assert renewed and after.succeeded == 1, after.errors
    # the attack was real: every connection stayed open (none refused, none dropped)
    assert flood.connect_errors == 0 and held == IDLE_CONNECTIONS
    assert flood.closed_by_router == 0


@pytest.mark.slow  # the control experiment of the V5 test beside it
def test_the_flood_is_real_against_zenoh_s_default_bound(
    router: lg.SecureRouter, tmp_path: Path
) -> None:
    """The same attack against a router with Zenoh's defaults (100 pending): locked out.

    Pins that the flood above is the reported attack and that the repository's bound is
    what keeps logins working (not, say, a flood that never reached the router).
    """
    repo_config = Path(lg.__file__).resolve().parents[3] / "config" / "zenoh-router.json5"
    text = repo_config.read_text()
    start = text.index("    unicast: {")
    end = text.index("    },", start) + len("    },")
    default = tmp_path / "zenoh-default.json5"
    default.write_text(text[:start] + text[end:])
    assert lg.router_limits(default)["accept_pending"] == 100  # Zenoh's default
    with lg.secure_router(tmp_path, config=default) as weak:
        with lg.idle_flood("127.0.0.1", weak.port, IDLE_CONNECTIONS) as flood:
            got = lg.logins(weak.endpoint, weak.env(), 2, interval_s=0.5, timeout_s=3.0)
        assert got.succeeded == 0
        assert flood.closed_by_router > 0  # the links beyond 100 were refused
        # ... and the router works again once the flood is gone
        assert lg.logins(weak.endpoint, weak.env(), 1, timeout_s=LOGIN_TIMEOUT_S).succeeded == 1
