"""``lap up``: the router and every service, supervised, until Ctrl-C."""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import threading
import time
from pathlib import Path
from types import FrameType

import zenoh

from lap_common.bus import keys, registry, security
from lap_common.bus.zenoh_config import (
    CREDENTIAL_VARS,
    DEFAULT_PORT,
    ConfigError,
    check_endpoint,
    check_endpoints,
    client_config,
    connect_endpoints,
    endpoint,
)
from lap_common.tools.cli.common import (
    CommandError,
    SubParsers,
    add_cell_argument,
    use_cell,
)
from lap_common.tools.supervisor import (
    Child,
    OsUser,
    UserSetupError,
    chown_tree,
    lap_command,
    port_open,
    prepare_service_users,
    wait_for_port,
)

log = logging.getLogger(__name__)


def register(sub: SubParsers) -> None:
    p = sub.add_parser(
        "up",
        help="start a cell's services (and the router, unless one answers); Ctrl-C stops all",
        description=(
            "Starts every service in the registry for one cell (--cell NAME, keys "
            "lap/<cell>/...), each in its own process group with LAP_CELL, LAP_SESSION, "
            "LAP_ZENOH_CONNECT, LAP_DATA_DIR (DATA/cells/<cell>) and LAP_RECORDINGS_DIR "
            "(RECORDINGS/<cell>) set. The router: the one that answers at --port or "
            "LAP_ZENOH_CONNECT is joined (several cells share one router), else `lap router` "
            "is started listening there. A service that exits is restarted with exponential "
            "back-off (0.5 s doubling to 30 s). Ctrl-C (or SIGTERM) stops the services, then "
            "the router (SIGINT, SIGKILL after 5 s). --secure: the router requires a user and "
            "password and applies LAP's access control; each service authenticates as its own "
            "Zenoh user with only its own password, handed over on a pipe (credentials "
            "generated into $LAP_DATA_DIR/secrets on first use, mode 0600); run as root, each "
            "service also runs as its own system user (lap-<name>, created on demand)."
        ),
    )
    p.add_argument(
        "--port",
        type=int,
        help=f"the router's port on 127.0.0.1 (default: LAP_ZENOH_CONNECT's, else {DEFAULT_PORT})",
    )
    add_cell_argument(p, "the robot cell these services form")
    p.add_argument(
        "--no-router", action="store_true", help="use a router that already runs (e.g. zenohd)"
    )
    hosts = p.add_argument_group(
        "several hosts", "a router per host, joined with explicit endpoints (no scouting)"
    )
    hosts.add_argument(
        "--listen",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="the router lap up starts also listens here, e.g. tcp/10.0.0.1:7447 (this host's "
        "address, for the other hosts' routers; repeatable)",
    )
    hosts.add_argument(
        "--peer",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="the router lap up starts connects to another host's router, e.g. "
        "tcp/10.0.0.2:7447 (repeatable; retried until it answers and after the link is lost)",
    )
    hosts.add_argument(
        "--router-name",
        metavar="NAME",
        help="the started router's name (lap/<cell>/alive/NAME; default router): give each "
        "host's router its own, e.g. router-a",
    )
    hosts.add_argument(
        "--connect",
        metavar="ENDPOINT",
        help="start no router: the services connect to the router at ENDPOINT, e.g. "
        "tcp/10.0.0.1:7447 (on a host without a router of its own; as --no-router with "
        "LAP_ZENOH_CONNECT=ENDPOINT)",
    )
    p.add_argument("--session", help="session id (default: LAP_SESSION or a new one)")
    live = p.add_mutually_exclusive_group()
    live.add_argument(
        "--rerun-connect",
        metavar="URL",
        help="also stream every service's recording live to the Rerun viewer (or `rerun "
        "--serve-grpc` server) at URL, e.g. rerun+http://127.0.0.1:9876/proxy",
    )
    live.add_argument(
        "--rerun-viewer",
        action="store_true",
        help="also stream every service live to ONE Rerun viewer: the one on "
        "127.0.0.1:--rerun-port, started (bound to 127.0.0.1) if none runs; it stays open "
        "after Ctrl-C",
    )
    p.add_argument(
        "--rerun-port", type=int, default=9876, metavar="P", help="--rerun-viewer's port (9876)"
    )
    p.add_argument(
        "--only", action="append", metavar="NAME", help="start only these services (repeatable)"
    )
    p.add_argument(
        "--library",
        action="store_true",
        help="also run the skill library shared by every cell (lap/library; one per factory: "
        "its releases in $LAP_DATA_DIR/library, or LAP_LIBRARY_DIR)",
    )
    p.add_argument(
        "--extra",
        action="append",
        default=[],
        metavar="NAME=MODULE",
        help="also supervise `python -m MODULE` as NAME (development, tests)",
    )
    p.add_argument(
        "--secure",
        action="store_true",
        help="user/password authentication and access control: the router admits only the "
        "roles' users, each service runs as its own user (credentials generated on first use)",
    )
    p.add_argument(
        "--same-user",
        action="store_true",
        help="with --secure as root: run every service as root too (no separate users: a "
        "compromised service could read every role's password)",
    )
    p.add_argument(
        "--secrets",
        metavar="DIR",
        help="with --secure: the credentials directory (default LAP_SECRETS_DIR, else "
        "$LAP_DATA_DIR/secrets)",
    )
    p.set_defaults(handler=run)


def _children(args: argparse.Namespace, env: dict[str, str]) -> list[Child]:
    entries = [(s.name, s.module, list(s.args)) for s in registry.SERVICES]
    for item in args.extra:
        name, sep, module = item.partition("=")
        if not sep or not name or not module:
            raise CommandError(f"--extra {item!r}: expected NAME=MODULE")
        entries.append((name, module, []))
    if args.only:
        unknown = set(args.only) - {e[0] for e in entries}
        if unknown:
            known = ", ".join(e[0] for e in entries) or "none"
            raise CommandError(f"--only: unknown service {sorted(unknown)[0]!r} (known: {known})")
        entries = [e for e in entries if e[0] in args.only]
    children = [
        Child(name, [sys.executable, "-m", module, *a], dict(env)) for name, module, a in entries
    ]
    if getattr(args, "library", False):
        children.append(Child(security.LIBRARY_ROLE, [sys.executable, "-m", LIBRARY_MODULE],
                              dict(env)))  # fmt: skip
    return children


#: The library service (not in registry.SERVICES: one per factory, not one per cell).
LIBRARY_MODULE = "services.library"


def _refuse_a_stranger(router: Child, port: int) -> None:
    """Our router is down (it exited, or its restart did) and someone else listens on its
    port: restarting ours would fail, and the services would reconnect to the stranger."""
    if router.proc is None and port_open(port):
        raise CommandError(
            f"127.0.0.1:{port} was taken by another process while the router was down: "
            "stopping the stack (the services would attach to it)"
        )


def _start_router(router: Child, port: int, stop: threading.Event) -> None:
    """Start the router and wait until it listens, before any service starts.

    A router that exits with a code of its own before its port opened did not start (a port
    in use, a bad configuration: its error is on stderr). One killed by a signal was stopped
    from outside, perhaps after it listened (the probe here runs every 50 ms, so a kill
    right after the router's listen() goes unseen): it is restarted like any later crash,
    and a port that another process took meanwhile is reported as such, whether that is
    seen while ours is down or when the restart fails.
    """
    router.start()
    while not stop.is_set():
        _refuse_a_stranger(router, port)
        if router.proc is None:  # down: restarted after its back-off
            router.check(time.monotonic())
            stop.wait(0.05)
            continue
        try:
            wait_for_port(port, proc=router.proc)
            return
        except TimeoutError as exc:
            raise CommandError(f"the router did not start: {exc}") from None
        except RuntimeError as exc:
            if router.restarts == 0 and router.proc.returncode >= 0:
                raise CommandError(f"the router did not start: {exc}") from None
            router.check(time.monotonic())  # logs the exit, schedules the restart


def _own_credentials() -> dict[str, str]:
    """This shell's credential variables (a router that wants them: ``lap up`` joins it
    as whoever runs it)."""
    return {k: os.environ[k] for k in CREDENTIAL_VARS if k in os.environ}


def _role(child: Child, secrets: security.Secrets) -> str:
    """A child's role: its name's (an unknown name, e.g. ``--extra``: the operator's)."""
    if child.name == security.LIBRARY_ROLE:
        return security.LIBRARY_ROLE
    return child.name if child.name in secrets.roles else security.OPERATOR


def _secure(
    children: list[Child],
    secrets: security.Secrets,
    users: dict[str, OsUser] | None = None,
    homes: Path | None = None,
) -> None:
    """Each child authenticates as its role with only its own password (issue 17, V6).

    The password goes to the child on a pipe at every start (``LAP_ZENOH_PASSWORD_FD``),
    never as a path or a value in its environment. ``users`` (``lap up`` as root): each
    child runs as its role's system user, with ``HOME`` under ``homes``; that user can
    read no file of the secrets directory and no other service's memory.
    """
    # A password (file) in the environment would win over, or travel with, the pipe.
    for var in CREDENTIAL_VARS:
        os.environ.pop(var, None)
    for child in children:
        role = _role(child, secrets)
        if role == security.LIBRARY_ROLE:  # no cell's: user "library"
            child.env["LAP_ZENOH_USER"] = security.LIBRARY_ROLE
            child.secret_file = security.password_file(secrets.directory, role)
        else:
            child.env["LAP_ZENOH_USER"] = secrets.user(role)
            child.secret_file = secrets.password_file(role)
        if users is not None:
            child.user = users[role]
            if homes is not None:
                child.env["HOME"] = str((homes / role).resolve())


def _live_url(args: argparse.Namespace, data_dir: Path) -> str | None:
    """Where every service streams live (``--rerun-connect``, ``--rerun-viewer``), if anywhere."""
    from lap_common.bus import recording

    if args.rerun_connect:
        try:
            recording.viewer_address(args.rerun_connect)
        except ValueError as exc:
            raise CommandError(f"--rerun-connect: {exc}") from None
        if not recording.viewer_listening(args.rerun_connect):
            log.warning(
                "--rerun-connect %s: nothing listens there now; start the viewer first "
                "(services that find none record to their files only)",
                args.rerun_connect,
            )
        return str(args.rerun_connect)
    if getattr(args, "rerun_viewer", False):
        from lap_common.tools.viewer import ViewerError, ensure_viewer

        if not 0 < args.rerun_port < 65536:
            raise CommandError(f"--rerun-port {args.rerun_port}: not a TCP port")
        try:
            url, pid = ensure_viewer(args.rerun_port, log_file=data_dir / "rerun-viewer.log")
        except ViewerError as exc:
            raise CommandError(f"--rerun-viewer: {exc}") from None
        if pid is None:
            print(f"rerun viewer: using the one on 127.0.0.1:{args.rerun_port}", flush=True)
        else:
            print(f"rerun viewer: started (pid {pid}; stays open after Ctrl-C)", flush=True)
        return url
    return os.environ.get(recording.CONNECT_VAR) or None


def _port(args: argparse.Namespace) -> int:
    """The router's port: ``--port``, else ``LAP_ZENOH_CONNECT``'s (one on this machine:
    ``lap up`` starts a router there when none answers), else 7447."""
    if args.port is not None:
        port = int(args.port)
    elif os.environ.get("LAP_ZENOH_CONNECT"):
        try:
            first = connect_endpoints()[0]
        except ConfigError as exc:
            raise CommandError(str(exc)) from None
        proto, _, hostport = first.partition("/")
        host, _, port_s = hostport.rpartition(":")
        if proto != "tcp" or host not in ("127.0.0.1", "localhost") or not port_s.isdigit():
            raise CommandError(
                f"LAP_ZENOH_CONNECT={first}: lap up needs tcp/127.0.0.1:PORT (it starts the "
                "router there when none answers); for another router use --no-router"
            )
        port = int(port_s)
    else:
        port = DEFAULT_PORT
    if not 0 < port < 65536:
        raise CommandError(f"--port {port}: not a TCP port")
    return port


#: Why a secure router does not peer (yet).
SECURE_PEERING = (
    "--secure with --peer is not supported yet: the routers would have to log in to each "
    "other and the access control cover the links between them; peer without --secure on a "
    "network you trust (docs/backbone.md#several-hosts)"
)


def _router_args(args: argparse.Namespace) -> list[str]:
    """``lap router`` arguments for ``--listen``, ``--peer`` and ``--router-name`` (each
    endpoint checked, a bad one named); refused beside ``--connect`` or ``--no-router``
    (no router of ours)."""
    try:
        if args.connect:
            check_endpoint(args.connect, "--connect")
        listen = check_endpoints(args.listen, "--listen")
        peers = check_endpoints(args.peer, "--peer")
    except ConfigError as exc:
        raise CommandError(str(exc)) from None
    named = ["--name", args.router_name] if args.router_name else []
    if args.connect and (args.port is not None or listen or peers or named):
        raise CommandError(
            "--connect starts no router: it cannot go with --port, --listen, --peer or "
            "--router-name"
        )
    if args.no_router and (listen or peers or named):
        raise CommandError(
            "--listen, --peer and --router-name configure the router lap up starts: not "
            "with --no-router"
        )
    if args.secure and peers:
        raise CommandError(SECURE_PEERING)
    listening = [a for ep in listen for a in ("--listen", ep)]
    return listening + [a for ep in peers for a in ("--peer", ep)] + named


def _router_answers(port: int, cell: str, client_env: dict[str, str]) -> bool:
    """Whether a Zenoh router answers on 127.0.0.1:``port`` for ``cell`` (a session opens
    with ``client_env``'s credentials): join it. False when nothing listens; a listener
    that refuses the session is an error that says why (a refused login, or no router)."""
    if not port_open(port):
        return False
    ep = endpoint(port)
    try:
        cfg = client_config([ep], env=client_env, cell=cell)
    except ConfigError as exc:
        raise CommandError(str(exc)) from None
    try:
        zenoh.open(cfg).close()  # type: ignore[no-untyped-call]
    except zenoh.ZError:
        # zenoh reports a refused login and a listener that speaks no Zenoh alike
        who = client_env.get("LAP_ZENOH_USER")
        as_who = f"as {who!r}" if who else "without credentials"
        raise CommandError(
            f"127.0.0.1:{port} is in use but refused a Zenoh session {as_who}: either a "
            "secure router that refused the login (authentication refused: a router reads "
            f"its users when it starts, so create cell {cell}'s credentials with `lap secure "
            f"init --cell {cell}` in its secrets directory before starting it, or restart it; "
            "without --secure, lap up joins as LAP_ZENOH_USER) or another program (use --port)"
        ) from None
    return True


def run(args: argparse.Namespace) -> int:
    if not args.verbose:
        logging.getLogger().setLevel(logging.INFO)
    cell = use_cell(args)
    router_args = _router_args(args)  # a bad endpoint is named before the slow import
    from lap_common.bus import recording  # rerun is a heavy import: only for this command

    # --connect, or --no-router with LAP_ZENOH_CONNECT (and no --port): the services use
    # that router as given, wherever it is (zenohd in compose, another host)
    if args.connect:
        os.environ["LAP_ZENOH_CONNECT"] = args.connect
        args.no_router = True
    given = os.environ.get("LAP_ZENOH_CONNECT") if args.no_router and args.port is None else None
    if given:
        try:
            connect = ",".join(connect_endpoints())
        except ConfigError as exc:
            raise CommandError(str(exc)) from None
        port = 0
    else:
        port = _port(args)
        connect = endpoint(port)
    session = args.session or os.environ.get("LAP_SESSION") or recording.new_session_id()
    try:
        recording.check_session_id(session)
    except ValueError as exc:
        raise CommandError(str(exc)) from None
    # Cells do not mix: each has its recordings and data (skills, homes) folder; the
    # secrets directory (the router's, every cell's users) stays $LAP_DATA_DIR/secrets.
    data_root = Path(os.environ.get("LAP_DATA_DIR", "data"))
    rec_root = recording.recordings_root() / cell
    data_dir = data_root / "cells" / cell
    try:
        (rec_root / session).mkdir(parents=True, exist_ok=True)
        data_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise CommandError(f"cannot create {exc.filename}: {exc.strerror}") from None
    old_store = data_root / "skills"  # where lap up kept the (default cell's) skills before
    if cell == keys.DEFAULT_CELL and old_store.is_dir() and not (data_dir / "skills").exists():
        log.warning(
            "%s holds a skill store from before cells; cell %s's is %s: move it there "
            "(mv %s %s) to keep using it",
            old_store, cell, data_dir / "skills", old_store, data_dir / "skills",
        )  # fmt: skip
    env = {
        keys.CELL_VAR: cell,
        "LAP_SESSION": session,
        "LAP_ZENOH_CONNECT": connect,
        "LAP_RECORDINGS_DIR": str(rec_root.resolve()),
        "LAP_DATA_DIR": str(data_dir.resolve()),
    }
    library_dir = data_root / "library"
    if args.library:  # the factory's, beside the cells' data
        env["LAP_LIBRARY_DIR"] = str(library_dir.resolve())
    if args.secrets and not args.secure:
        raise CommandError("--secrets needs --secure")
    if args.same_user and not args.secure:
        raise CommandError("--same-user needs --secure")
    children = _children(args, env)
    secrets: security.Secrets | None = None
    if args.secure:
        secrets_dir = (
            Path(args.secrets)
            if args.secrets
            else security.default_secrets_dir({**os.environ, "LAP_DATA_DIR": str(data_root)})
        )
        try:
            secrets = security.init_secrets(secrets_dir, cell=cell)
            if args.library:  # the library's user, "library" (in no cell)
                security.init_secrets(secrets_dir, (security.LIBRARY_ROLE,))
        except security.SecretsError as exc:
            raise CommandError(f"credentials: {exc}") from None
        users: dict[str, OsUser] | None = None
        if os.geteuid() == 0 and not args.same_user:
            roles = sorted({_role(c, secrets) for c in children})
            try:
                users = prepare_service_users(roles, data_dir, rec_root / session)
                if security.LIBRARY_ROLE in users:  # its releases are its own
                    lib = users[security.LIBRARY_ROLE]
                    library_dir.mkdir(parents=True, exist_ok=True)
                    chown_tree(library_dir, lib.uid, lib.gid)
            except UserSetupError as exc:
                raise CommandError(str(exc)) from None
        elif not args.same_user:
            log.warning(
                "lap up --secure runs as uid %d, not root: every service runs as this one "
                "user, so a compromised service could read the others' passwords (they get "
                "them on a pipe, but the files are this user's); run as root for one system "
                "user per service (docs/backbone.md#security)",
                os.geteuid(),
            )
        _secure(children, secrets, users, data_dir / "home")

    stop = threading.Event()

    def _on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, _on_signal)

    router: Child | None = None
    probe_env = secrets.client_env(security.OPERATOR) if secrets is not None else _own_credentials()
    joined = not args.no_router and _router_answers(port, cell, probe_env)
    if joined and router_args:
        raise CommandError(
            "--listen, --peer and --router-name configure the router lap up starts, but one "
            f"already answers on 127.0.0.1:{port}: give them to that router (`lap router "
            "--listen ... --peer ...`), or stop it"
        )
    if not args.no_router and not joined:
        argv = lap_command("router", "--listen", endpoint(port), *router_args)
        if secrets is not None:
            argv += ["--secure", "--dictionary", str(secrets.dictionary.resolve())]
        router = Child("router", argv, env)
    live_url = _live_url(args, data_root)
    if live_url:  # every service streams to the same viewer
        for child in children:
            child.env[recording.CONNECT_VAR] = live_url
    print(f"cell {cell}", flush=True)
    print(f"session {session}", flush=True)
    print(f"recordings {rec_root / session}", flush=True)
    print(f"zenoh {connect}" + (" (joined the router there)" if joined else ""), flush=True)
    if live_url:
        print(f"live {live_url}", flush=True)
    if secrets is not None:
        where = secrets.directory.resolve()
        print(f"secure: user/password + access control; credentials in {where}", flush=True)
        op = secrets.client_env(security.OPERATOR)
        print("  operator clients: export " + " ".join(f"{k}={v}" for k, v in op.items()))
    try:
        if router is not None:
            _start_router(router, port, stop)
            if stop.is_set():  # Ctrl-C while it started
                return 0
        for child in children:
            child.start()
        names = ", ".join(c.name for c in children) or "no services yet"
        what = "router + " if router is not None else ""
        print(f"up: {what}{names} in cell {cell}; Ctrl-C stops everything", flush=True)
        while not stop.wait(0.2):
            now = time.monotonic()
            if router is not None:
                _refuse_a_stranger(router, port)
                router.check(now)
            for child in children:
                child.check(now)
    finally:
        for child in reversed(children):
            child.stop()
        if router is not None:
            router.stop()
        print("down", flush=True)
    return 0
