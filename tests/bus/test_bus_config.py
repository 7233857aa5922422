"""The one Zenoh configuration builder: endpoints, multicast always off, credentials."""

from __future__ import annotations

from pathlib import Path

import pytest
import zenoh

from lap_common.bus import zenoh_config as zc
from lap_common.tools.supervisor import free_port


def test_defaults_are_a_loopback_client_without_scouting() -> None:
    cfg = zc.client_config(env={})
    assert zc.get_json(cfg, "mode") == "client"
    assert zc.get_json(cfg, "connect/endpoints") == ["tcp/127.0.0.1:7447"]
    assert zc.get_json(cfg, "scouting/multicast/enabled") is False
    assert zc.get_json(cfg, "scouting/gossip/enabled") is False


def test_connect_from_the_environment() -> None:
    env = {"LAP_ZENOH_CONNECT": "tcp/127.0.0.1:1234, tcp/127.0.0.1:5678"}
    cfg = zc.client_config(env=env)
    assert zc.get_json(cfg, "connect/endpoints") == ["tcp/127.0.0.1:1234", "tcp/127.0.0.1:5678"]
    with pytest.raises(zc.ConfigError, match="not an endpoint"):
        zc.client_config(env={"LAP_ZENOH_CONNECT": "localhost"})


@pytest.mark.parametrize(
    ("endpoint", "why"),
    [
        ("localhost", "no protocol"),
        ("tcp/10.0.0.2", "no port"),
        ("tcp/:7447", "no host"),
        ("tcp/10.0.0.2:0", "port '0' is not"),
        ("tcp/10.0.0.2:7447x", "port '7447x' is not"),
        ("tpc/10.0.0.2:7447", "unknown protocol 'tpc'"),
        ("tcp/", "no address"),
    ],
)
def test_a_bad_endpoint_is_named_with_what_is_wrong(endpoint: str, why: str) -> None:
    with pytest.raises(zc.ConfigError, match=f"--peer: '{endpoint}' .*{why}"):
        zc.router_config(env={}, peers=[endpoint])
    with pytest.raises(zc.ConfigError, match=f"LAP_ZENOH_CONNECT: '{endpoint}' .*{why}"):
        zc.client_config(env={"LAP_ZENOH_CONNECT": endpoint})


def test_good_endpoints_pass_unchanged() -> None:
    good = ["tcp/10.0.0.2:7447", "tcp/[fe80::1]:7447", "tcp/host-b.local:7447#iface=eth0",
            "tls/localhost:7447", "unixsock-stream//tmp/z.sock"]  # fmt: skip
    assert zc.check_endpoints(good, "x") == good


def test_a_router_peers_with_explicit_endpoints_and_keeps_retrying() -> None:
    """Several hosts (issue 16): a router connects to the others' routers it is told of,
    never scouts for them, and never gives up on one (a cut link comes back)."""
    cfg = zc.router_config(["tcp/10.77.0.2:7447"], env={}, peers=["tcp/10.77.0.1:7447"])
    assert zc.get_json(cfg, "connect/endpoints") == ["tcp/10.77.0.1:7447"]
    assert zc.get_json(cfg, "connect/timeout_ms") == -1
    assert zc.get_json(cfg, "connect/exit_on_failure") is False
    retry = zc.get_json(cfg, "connect/retry")
    assert isinstance(retry, dict) and retry["period_max_ms"] == zc.RETRY_MAX_MS
    assert zc.get_json(cfg, "scouting/multicast/enabled") is False
    assert zc.get_json(cfg, "scouting/gossip/enabled") is False
    alone = zc.router_config(env={})
    assert zc.get_json(alone, "connect/endpoints") == []


def test_a_config_file_cannot_turn_multicast_on(tmp_path: Path) -> None:
    f = tmp_path / "z.json5"
    f.write_text(
        '{mode: "peer", connect: {endpoints: ["tcp/127.0.0.1:9"]},'
        " scouting: {multicast: {enabled: true}, gossip: {enabled: true}}}"
    )
    cfg = zc.client_config(env={"ZENOH_CONFIG": str(f)})
    assert zc.get_json(cfg, "mode") == "peer"
    assert zc.get_json(cfg, "scouting/multicast/enabled") is False
    assert zc.get_json(cfg, "scouting/gossip/enabled") is False
    with pytest.raises(zc.ConfigError, match="does not exist"):
        zc.client_config(env={"ZENOH_CONFIG": str(tmp_path / "missing.json5")})


def test_the_router_file_is_shared_and_hardened() -> None:
    cfg = zc.router_config(["tcp/127.0.0.1:17447"], env={})
    assert zc.get_json(cfg, "mode") == "router"
    assert zc.get_json(cfg, "listen/endpoints") == ["tcp/127.0.0.1:17447"]
    assert zc.get_json(cfg, "scouting/multicast/enabled") is False
    # for zenohd in compose: REST on loopback only
    assert zc.get_json(cfg, "plugins/rest/http_port") == "127.0.0.1:8000"


def test_credentials_both_or_neither(tmp_path: Path) -> None:
    with pytest.raises(zc.ConfigError, match="both"):
        zc.client_config(env={"LAP_ZENOH_USER": "lap"})
    pw = tmp_path / "pw"
    pw.write_text("secret\n")
    pw.chmod(0o600)  # a password file others can read is refused
    cfg = zc.client_config(env={"LAP_ZENOH_USER": "lap", "LAP_ZENOH_PASSWORD_FILE": str(pw)})
    assert zc.get_json(cfg, "transport/auth/usrpwd/user") == "lap"
    assert zc.get_json(cfg, "transport/auth/usrpwd/password") == "secret"
    with pytest.raises(zc.ConfigError, match="LAP_ZENOH_PASSWORD_FILE"):
        zc.client_config(env={"LAP_ZENOH_USER": "u", "LAP_ZENOH_PASSWORD_FILE": str(pw) + "x"})


def test_user_password_against_a_real_router(tmp_path: Path) -> None:
    users = tmp_path / "users.txt"
    users.write_text("lap:secret\n")
    ep = zc.endpoint(free_port())
    cfg = zc.router_config([ep])
    cfg.insert_json5("transport/auth/usrpwd/dictionary_file", f'"{users}"')
    router = zenoh.open(cfg)
    try:
        ok = zenoh.open(
            zc.client_config([ep], env={"LAP_ZENOH_USER": "lap", "LAP_ZENOH_PASSWORD": "secret"})
        )
        ok.close()
        with pytest.raises(zenoh.ZError):
            zenoh.open(
                zc.client_config([ep], env={"LAP_ZENOH_USER": "lap", "LAP_ZENOH_PASSWORD": "no"})
            )
    finally:
        router.close()
