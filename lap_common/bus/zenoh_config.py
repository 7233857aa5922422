"""The one Zenoh configuration builder every LAP process uses.

- Client mode by default, connecting to explicit endpoints: ``tcp/127.0.0.1:7447``,
  or ``LAP_ZENOH_CONNECT`` (comma-separated endpoints), or everything from the file
  named by ``ZENOH_CONFIG``.
- Every session is in a cell (issue 16): Zenoh's ``namespace`` is ``lap/<cell>``, the cell
  from the ``cell`` argument, else ``LAP_CELL``, else ``default`` (a ``ZENOH_CONFIG`` file's
  own ``namespace`` is replaced too); ``cell=ALL_CELLS`` opens one without namespace, for
  the router and the tools that look at every cell (``lap status``).
- Multicast scouting is always off (and gossip too: LAP has one router), whatever
  a configuration file says: traffic must not leave loopback unasked.
- Optional user/password authentication: ``LAP_ZENOH_USER`` and
  ``LAP_ZENOH_PASSWORD``, or ``LAP_ZENOH_PASSWORD_FD`` (a descriptor ``lap up --secure``
  hands the password on), or ``LAP_ZENOH_PASSWORD_FILE`` (a file holding the password;
  refused unless private, mode 0600).
- The router (``lap router``, and zenohd in compose) reads ``config/zenoh-router.json5``.
  ``router_config(secure=True)`` adds user/password authentication (a dictionary file:
  ``dictionary_file``, ``LAP_ZENOH_DICTIONARY_FILE`` or ``$LAP_DATA_DIR/secrets/users.txt``)
  and the access control of :mod:`lap_common.bus.security`; ``zenohd_config`` exports the same
  for zenohd.
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Literal

import zenoh

from lap_common.bus import keys, security

DEFAULT_PORT = 7447
DEFAULT_ENDPOINT = f"tcp/127.0.0.1:{DEFAULT_PORT}"
#: The router configuration shared by ``lap router`` and zenohd.
ROUTER_CONFIG_FILE = Path(__file__).resolve().parents[2] / "config" / "zenoh-router.json5"

Mode = Literal["client", "peer", "router"]
#: ``client_config(cell=ALL_CELLS)``: no namespace, whole keys (``lap/<cell>/...``).
ALL_CELLS = "*"


class ConfigError(ValueError):
    """The Zenoh configuration (environment or file) is unusable."""


def endpoint(port: int, host: str = "127.0.0.1") -> str:
    return f"tcp/{host}:{port}"


#: The link protocols an endpoint may name (what zenoh 1.10.2's Python wheel carries), and
#: those whose address is ``HOST:PORT``.
PROTOCOLS = ("tcp", "tls", "udp", "quic", "ws", "unixsock-stream")
HOST_PORT_PROTOCOLS = ("tcp", "tls", "udp", "quic", "ws")


def check_endpoint(ep: str, what: str) -> str:
    """``ep`` if it is an endpoint like ``tcp/HOST:PORT``, else :class:`ConfigError` naming
    ``what`` (``--peer``, ``LAP_ZENOH_CONNECT``), the endpoint and what is wrong with it.

    Zenoh itself takes ``tcp/host`` (no port) into a configuration and only fails when it
    connects, in the background, with a log line; a router told to peer with it would run
    alone. Checked here so the mistake is named when the command starts.
    """
    text = ep.strip()
    proto, slash, rest = text.partition("/")
    address = re.split(r"[?#]", rest, maxsplit=1)[0]
    why = None
    if not slash or not proto:
        why = "no protocol"
    elif proto not in PROTOCOLS:
        why = f"unknown protocol {proto!r} (one of {', '.join(PROTOCOLS)})"
    elif not address:
        why = "no address"
    elif proto in HOST_PORT_PROTOCOLS:
        host, colon, port = address.rpartition(":")
        host = host[1:-1] if host.startswith("[") and host.endswith("]") else host
        if not colon or not host:
            why = "no port" if not colon else "no host"
        elif not port.isdigit() or not 0 < int(port) < 65536:
            why = f"port {port!r} is not a TCP/UDP port (1-65535)"
        elif any(c.isspace() or c in "/," for c in host):
            why = f"host {host!r} is not a host name or address"
    if why is not None:
        raise ConfigError(f"{what}: {ep!r} is not an endpoint like tcp/HOST:PORT ({why})")
    return text


def check_endpoints(eps: Sequence[str], what: str) -> list[str]:
    """:func:`check_endpoint` on each of ``eps``."""
    return [check_endpoint(ep, what) for ep in eps]


def connect_endpoints(env: Mapping[str, str] | None = None) -> list[str]:
    """Endpoints from ``LAP_ZENOH_CONNECT`` (comma-separated), default ``tcp/127.0.0.1:7447``;
    a malformed one is a :class:`ConfigError` naming it."""
    env = os.environ if env is None else env
    raw = env.get("LAP_ZENOH_CONNECT", "").strip()
    if not raw:
        return [DEFAULT_ENDPOINT]
    return check_endpoints([e for e in raw.split(",") if e.strip()], "LAP_ZENOH_CONNECT")


def _insert(cfg: zenoh.Config, key: str, value: object) -> None:
    try:
        cfg.insert_json5(key, json.dumps(value))
    except zenoh.ZError as exc:
        raise ConfigError(f"zenoh config {key}={value!r}: {exc}") from None


def _cell(cfg: zenoh.Config, cell: str | None, env: Mapping[str, str]) -> None:
    """The session's namespace: ``lap/<cell>`` (:func:`lap_common.bus.keys.namespace`)."""
    if cell == ALL_CELLS:
        _insert(cfg, "namespace", None)
        return
    if cell == keys.LIBRARY:  # the skill library's space, outside the cells
        _insert(cfg, "namespace", keys.LIBRARY_NAMESPACE)
        return
    try:
        ns = keys.namespace(cell if cell is not None else keys.current_cell(env))
    except keys.CellError as exc:
        raise ConfigError(str(exc) if cell is not None else f"{keys.CELL_VAR}: {exc}") from None
    _insert(cfg, "namespace", ns)


def _harden(cfg: zenoh.Config) -> None:
    """Settings no configuration may override."""
    _insert(cfg, "scouting/multicast/enabled", False)
    _insert(cfg, "scouting/gossip/enabled", False)


#: Transmission queue slots per priority (Zenoh's default is 2 batches; an express
#: sample is one batch). With 2, a 1 ms scheduling hiccup on a loaded machine drops
#: 1 kHz telemetry; 16 (the maximum) absorbs it. Mirrored in config/zenoh-router.json5.
TX_QUEUE_SIZE = 16
TX_QUEUE_PRIORITIES = ("interactive_high", "interactive_low", "data_high", "data")


#: A link that hears nothing for this long is dead (Zenoh's default is 10 s): a peer that
#: vanished without closing its socket loses its liveliness tokens this soon, which is
#: what robot-sim watches to stop a motion whose commander is gone. Keep-alives go out
#: 4 times per lease. Mirrored in config/zenoh-router.json5.
LEASE_MS = 3000
#: Reconnection after the router went away: first retry after 200 ms, then doubling up to
#: 1 s (Zenoh's default goes up to 4 s), so a restarted router has every service back
#: within about a second of listening again.
RETRY_INIT_MS = 200
RETRY_MAX_MS = 1000


def _retry(cfg: zenoh.Config) -> None:
    """Connections are retried after 200 ms, doubling to 1 s (clients and peering routers)."""
    _insert(
        cfg,
        "connect/retry",
        {"period_init_ms": RETRY_INIT_MS, "period_max_ms": RETRY_MAX_MS,
         "period_increase_factor": 2},
    )  # fmt: skip


def _peering(cfg: zenoh.Config) -> None:
    """A router's connections to its peers: never give up (a host that is down or cut off
    now is tried again until it answers), retried as fast as the clients' (200 ms doubling
    to 1 s), so a restored link carries traffic again about a second after it is back."""
    _insert(cfg, "connect/timeout_ms", -1)
    _insert(cfg, "connect/exit_on_failure", False)
    _retry(cfg)


def _tuning(cfg: zenoh.Config) -> None:
    for prio in TX_QUEUE_PRIORITIES:
        _insert(cfg, f"transport/link/tx/queue/size/{prio}", TX_QUEUE_SIZE)
    _insert(cfg, "transport/link/tx/lease", LEASE_MS)
    _retry(cfg)


#: The environment variables that carry a client's credentials.
CREDENTIAL_VARS = (
    "LAP_ZENOH_USER",
    "LAP_ZENOH_PASSWORD",
    "LAP_ZENOH_PASSWORD_FILE",
    security.PASSWORD_FD_VAR,
)


def credentials_env(env: Mapping[str, str] | None = None) -> dict[str, str]:
    """Only the credential variables of ``env`` (default: this process's environment), for
    a session to an explicit endpoint that must still authenticate."""
    env = os.environ if env is None else env
    return {k: env[k] for k in CREDENTIAL_VARS if k in env}


def _credentials(cfg: zenoh.Config, env: Mapping[str, str]) -> None:
    user = env.get("LAP_ZENOH_USER")
    password = env.get("LAP_ZENOH_PASSWORD")
    pw_file = env.get("LAP_ZENOH_PASSWORD_FILE")
    pw_fd = env.get(security.PASSWORD_FD_VAR)
    if pw_fd and password is None:  # handed over by lap up --secure (read once, kept)
        try:
            password = security.read_password_fd(pw_fd)
        except security.SecretsError as exc:
            raise ConfigError(str(exc)) from None
    if pw_file and password is None:
        try:  # must be private (0600): a password others can read is no password
            password = security.read_secret(pw_file)
        except security.SecretsError as exc:
            raise ConfigError(f"LAP_ZENOH_PASSWORD_FILE: {exc}") from None
    if (user is None) != (password is None):
        raise ConfigError("set both LAP_ZENOH_USER and a password (or neither)")
    if user is not None and password is not None:
        _insert(cfg, "transport/auth/usrpwd/user", user)
        _insert(cfg, "transport/auth/usrpwd/password", password)


def _from_file(path: str | Path) -> zenoh.Config:
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"zenoh config file {p} does not exist")
    try:
        return zenoh.Config.from_file(str(p))
    except zenoh.ZError as exc:
        raise ConfigError(f"zenoh config file {p}: {exc}") from None


def client_config(
    connect: Sequence[str] | None = None,
    *,
    mode: Mode = "client",
    env: Mapping[str, str] | None = None,
    cell: str | None = None,
) -> zenoh.Config:
    """The configuration of a LAP process that talks to the router.

    ``connect`` overrides the endpoints; otherwise ``ZENOH_CONFIG`` (a file) or
    ``LAP_ZENOH_CONNECT`` decides. ``cell``: the session's cell (namespace ``lap/<cell>``;
    default ``LAP_CELL``, else ``default``), :data:`ALL_CELLS` for none, or
    :data:`lap_common.bus.keys.LIBRARY` for the skill library's space ``lap/library``.
    """
    env = os.environ if env is None else env
    file = env.get("ZENOH_CONFIG")
    if file and connect is None:
        cfg = _from_file(file)
    else:
        cfg = zenoh.Config()
        _insert(cfg, "mode", mode)
        eps = check_endpoints(connect, "--connect") if connect else connect_endpoints(env)
        _insert(cfg, "connect/endpoints", eps)
        # Fail fast when the router is not there, instead of retrying for ever.
        _insert(cfg, "connect/timeout_ms", 3000)
        _insert(cfg, "connect/exit_on_failure", True)
        _insert(cfg, "listen/endpoints", [])
        _tuning(cfg)
    _credentials(cfg, env)
    _cell(cfg, cell, env)
    _harden(cfg)
    return cfg


def router_config(
    listen: Sequence[str] | None = None,
    *,
    file: str | Path | None = None,
    env: Mapping[str, str] | None = None,
    secure: bool = False,
    dictionary_file: str | Path | None = None,
    cell: str | None = None,
    peers: Sequence[str] = (),
) -> zenoh.Config:
    """The embedded router's configuration: the repository's file, listening on ``listen``.

    ``peers``: the routers on other hosts this one connects to (``tcp/HOST:PORT``, explicit:
    there is no scouting). The connection is made in the background and retried for as
    long as the router runs, also after the link was lost (:func:`_peering`); either router
    may name the other, or both may. Routers so joined route every key between their
    clients: services on any host (docs/backbone.md#several-hosts).

    The router routes every cell; ``cell`` (default ``LAP_CELL``, else ``default``) is only
    the namespace of its own session, where it holds ``alive/router`` and answers
    ``status/router`` (the namespace applies to the router's local session, not to what it
    routes: measured, zenoh 1.10.2).

    ``secure``: sessions must authenticate with a user and password of the dictionary
    file (``dictionary_file``, else ``LAP_ZENOH_DICTIONARY_FILE``, else
    ``$LAP_DATA_DIR/secrets/users.txt``; it must be private, mode 0600) and the access
    control of :func:`lap_common.bus.security.acl_config` applies (default deny), for
    every cell that has users in the dictionary (:func:`~lap_common.bus.security.dictionary_cells`).
    """
    env = os.environ if env is None else env
    cfg = _from_file(file or ROUTER_CONFIG_FILE)
    _insert(cfg, "mode", "router")
    if listen is not None:
        _insert(cfg, "listen/endpoints", check_endpoints(listen, "--listen"))
    _insert(cfg, "connect/endpoints", check_endpoints(peers, "--peer"))
    if peers:
        _peering(cfg)
    if secure:
        _secure(cfg, dictionary_path(dictionary_file, env))
    _cell(cfg, cell, env)
    _harden(cfg)
    return cfg


def dictionary_path(
    dictionary_file: str | Path | None = None, env: Mapping[str, str] | None = None
) -> Path:
    """The router's ``user:password`` file: the argument, ``LAP_ZENOH_DICTIONARY_FILE``, or
    ``users.txt`` in :func:`lap_common.bus.security.default_secrets_dir`."""
    env = os.environ if env is None else env
    if dictionary_file is not None:
        return Path(dictionary_file)
    explicit = env.get("LAP_ZENOH_DICTIONARY_FILE")
    if explicit:
        return Path(explicit)
    return security.default_secrets_dir(env) / security.DICTIONARY_FILE


def _secure(
    cfg: zenoh.Config,
    dictionary: Path,
    *,
    check: bool = True,
    cells: Sequence[str] = (keys.DEFAULT_CELL,),
) -> None:
    """User/password authentication against ``dictionary`` and the LAP access control (for
    ``cells``; with ``check``: for the cells of the dictionary's users)."""
    if check:
        try:
            users = security.read_dictionary(dictionary)
        except security.SecretsError as exc:
            raise ConfigError(
                f"secure router: {exc} (create the credentials with `lap secure init`)"
            ) from None
        dictionary = dictionary.resolve()
        cells = security.dictionary_cells(users)
    _insert(cfg, "transport/auth/usrpwd/dictionary_file", str(dictionary))
    _insert(cfg, "access_control", security.acl_config(cells=cells))


#: The sections of a router configuration that ``zenohd_config`` exports.
ZENOHD_SECTIONS = ("mode", "listen", "connect", "scouting", "transport", "access_control")


def zenohd_config(
    dictionary_file: str | Path,
    *,
    file: str | Path | None = None,
    env: Mapping[str, str] | None = None,
    cells: Sequence[str] = (keys.DEFAULT_CELL,),
) -> dict[str, Any]:
    """The secure router configuration as a JSON document for zenohd (compose).

    The same settings as ``router_config(secure=True)`` (the repository's file, hardened,
    with authentication and access control), with the dictionary at ``dictionary_file``
    as zenohd will see it (a path inside its container, not checked here), granting
    ``cells`` (the dictionary's: :func:`lap_common.bus.security.dictionary_cells`). No
    ``plugins`` section: the REST plugin runs inside the router, beyond the access
    control, so a secure zenohd must not load it.
    """
    cfg = router_config(file=file, env={} if env is None else env)
    _secure(cfg, Path(dictionary_file), check=False, cells=cells)
    return {section: _unset_dropped(get_json(cfg, section)) for section in ZENOHD_SECTIONS}


def _unset_dropped(value: Any) -> Any:
    """Drop ``null`` (unset: Zenoh's default) members, recursively, and emptied objects."""
    if not isinstance(value, dict):
        return value
    out = {}
    for k, v in value.items():
        v = _unset_dropped(v)
        if v is not None and v != {}:
            out[k] = v
    return out


def get_json(cfg: zenoh.Config, key: str) -> object:
    """Read one setting back (used by tests and ``lap router`` to report what it listens on)."""
    value: object = cfg.get_json(key)
    if isinstance(value, str):
        try:
            return json.loads(value)
        except json.JSONDecodeError:
            return value
    return value
