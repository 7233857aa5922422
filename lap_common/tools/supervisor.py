"""Child processes: start in their own process group, stop with SIGINT then SIGKILL, restart.

Used by ``lap up`` (router and services), ``lap bench bus`` and the tests (a router on a
free port), so that every one of them stops exactly the processes it started.
"""

from __future__ import annotations

import contextlib
import ctypes
import grp
import logging
import os
import pwd
import shutil
import signal
import socket
import stat
import subprocess
import sys
import time
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from lap_common.bus import keys, security
from lap_common.bus import messages as m
from lap_common.bus.runtime import RemoteError, request
from lap_common.bus.zenoh_config import client_config, endpoint

log = logging.getLogger(__name__)

#: Seconds a child gets to exit after SIGINT before it is killed.
STOP_TIMEOUT_S = 5.0


def clean_env() -> dict[str, str]:
    """This process's environment without any ``LAP_*`` or ``ZENOH_*`` setting: for a child
    that must not inherit the outer shell's router, session or credentials."""
    return {k: v for k, v in os.environ.items() if not k.startswith(("LAP_", "ZENOH_"))}


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port nobody listens on right now (the OS picks it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def port_open(port: int, host: str = "127.0.0.1") -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.settimeout(0.2)
        return s.connect_ex((host, port)) == 0


def busy_endpoints(endpoints: Sequence[str]) -> list[str]:
    """The ``tcp/HOST:PORT`` endpoints of ``endpoints`` where something already accepts
    connections: a router told to listen there would fail to bind, or (with host
    networking, where the services find "a router" on the port) be replaced by a stranger."""
    busy = []
    for ep in endpoints:
        if not ep.startswith("tcp/"):
            continue
        host, _, port = ep.removeprefix("tcp/").rpartition(":")
        try:
            number = int(port.split("#", 1)[0])
        except ValueError:
            continue
        host = host.strip("[]") or "127.0.0.1"
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        with socket.socket(family, socket.SOCK_STREAM) as probe:
            probe.settimeout(0.2)
            try:
                if probe.connect_ex((host, number)) == 0:
                    busy.append(ep)
            except OSError:  # an address this machine cannot reach: nobody of ours there
                continue
    return busy


def listening_inodes(port: int, proc: Path = Path("/proc")) -> set[int]:
    """Inodes of the TCP sockets listening on ``port`` in this network namespace (IPv4 and
    IPv6, any address), from ``proc/net/tcp{,6}``."""
    inodes: set[int] = set()
    for table in ("tcp", "tcp6"):
        try:
            lines = (proc / "net" / table).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            f = line.split()
            # local_address is HEXIP:HEXPORT; st 0A is LISTEN; inode is field 9
            if len(f) > 9 and f[3] == "0A" and int(f[1].rsplit(":", 1)[1], 16) == port:
                inodes.add(int(f[9]))
    return inodes


def listener_pids(port: int, proc: Path = Path("/proc")) -> list[int]:
    """The processes this process can see that hold a socket listening on ``port``.

    Empty while nobody listens, and also when the listener is a process outside this PID
    namespace or another user's: in a container with host networking, "the router on 7447
    is a stranger" (another stack's router, started first)."""
    inodes = listening_inodes(port, proc)
    if not inodes:
        return []
    targets = {f"socket:[{i}]" for i in inodes}
    pids = []
    for entry in proc.iterdir():
        if not entry.name.isdigit():
            continue
        try:
            fds = list((entry / "fd").iterdir())
        except OSError:  # gone, or not ours to look at
            continue
        for fd in fds:
            try:
                if os.readlink(fd) in targets:
                    pids.append(int(entry.name))
                    break
            except OSError:
                continue
    return sorted(pids)


def unanswered(session: zenoh.Session, names: list[str], timeout: float) -> dict[str, str]:
    """``{name: why}`` for each service that did not answer its status query correctly."""
    out = {}
    deadline = time.monotonic() + timeout
    for name in names:
        left = max(deadline - time.monotonic(), 0.1)
        try:
            info = request(
                session, keys.status(name), m.StatusRequest(), m.StatusInfo, timeout=left
            )
        except (RemoteError, TimeoutError, ValueError) as exc:
            out[name] = str(exc)
            continue
        if info.name != name:
            out[name] = f"the reply on {keys.status(name)} claims to be {info.name!r}"
    return out


def lap_command(*args: str) -> list[str]:
    """``lap ARGS`` run with this interpreter (no reliance on PATH)."""
    return [sys.executable, "-m", "lap_common.tools.cli", *args]


def spawn(
    argv: Sequence[str],
    env: Mapping[str, str] | None = None,
    *,
    die_with_parent: bool = False,
    log_file: Path | None = None,
    pass_fds: Sequence[int] = (),
    user: OsUser | None = None,
) -> subprocess.Popen[bytes]:
    """Start ``argv`` in a new session (its own process group, pgid == pid).

    ``log_file``: append the child's stdout and stderr there (default: inherit ours).

    ``die_with_parent`` (Linux): the child gets SIGTERM if this process dies without
    stopping it (e.g. ``lap up`` killed with SIGKILL). Only for single-threaded parents:
    it runs code between fork and exec.

    ``pass_fds``: descriptors the child inherits (a password pipe). ``user``: run the
    child as this user, its group and :data:`~lap_common.bus.security.OS_GROUP` only
    (needs root).
    """
    full_env = dict(os.environ)
    if env:
        full_env.update(env)
    preexec = _die_with_parent if die_with_parent and sys.platform == "linux" else None
    # PR_SET_PDEATHSIG survives the change of user: Popen changes ids before preexec_fn.
    uid = None if user is None else user.uid
    gid = None if user is None else user.gid
    groups = None if user is None else list(user.groups)
    with contextlib.ExitStack() as stack:
        out = None if log_file is None else stack.enter_context(open(log_file, "ab"))
        return subprocess.Popen(  # the child keeps its own descriptor of the log
            list(argv),
            env=full_env,
            start_new_session=True,
            preexec_fn=preexec,
            stdout=out,
            stderr=None if out is None else subprocess.STDOUT,
            pass_fds=tuple(pass_fds),
            user=uid,
            group=gid,
            extra_groups=groups,
        )


def _die_with_parent() -> None:
    # ctypes is imported at the top: after a change of user the child may not be able
    # to read the standard library any more
    pr_set_pdeathsig = 1
    ctypes.CDLL(None, use_errno=True).prctl(pr_set_pdeathsig, int(signal.SIGTERM), 0, 0, 0)


def stop(proc: subprocess.Popen[bytes], timeout: float = STOP_TIMEOUT_S) -> int:
    """SIGINT to the child's process group; SIGKILL after ``timeout``; then SIGKILL to
    whatever of the group outlived the child (a wrapper's own child, e.g. the rerun viewer
    binary that the ``rerun`` script runs). Returns the exit code."""
    if proc.poll() is None:
        _signal_group(proc, signal.SIGINT)
        try:
            proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            log.warning(
                "pid %d did not stop within %.1f s after SIGINT: killing", proc.pid, timeout
            )
    _signal_group(proc, signal.SIGKILL)  # also reaps anything left in the group
    return proc.wait()


def _signal_group(proc: subprocess.Popen[bytes], sig: signal.Signals) -> None:
    # The group is the child's own (start_new_session): never anyone else's.
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(proc.pid, sig)


def wait_for_port(
    port: int, timeout: float = 15.0, proc: subprocess.Popen[bytes] | None = None
) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc is not None and proc.poll() is not None:
            raise RuntimeError(
                f"process {proc.pid} exited with {proc.returncode} before port {port} opened"
            )
        if port_open(port):
            return
        time.sleep(0.05)
    raise TimeoutError(f"nothing listens on 127.0.0.1:{port} after {timeout:g} s")


@dataclass
class Router:
    port: int
    proc: subprocess.Popen[bytes]

    @property
    def endpoint(self) -> str:
        return endpoint(self.port)


@contextlib.contextmanager
def router_process(
    port: int | None = None, env: Mapping[str, str] | None = None
) -> Iterator[Router]:
    """``lap router`` on ``port`` (default: a free one) for the duration of the block."""
    port = port or free_port()
    proc = spawn(lap_command("router", "--listen", endpoint(port)), env)
    try:
        wait_for_port(port, proc=proc)
        wait_for_token(endpoint(port), keys.alive("router"), proc=proc)
        yield Router(port, proc)
    finally:
        stop(proc)


@dataclass
class Up:
    """A running ``lap up``: its router endpoint, process, data and recordings directories."""

    port: int
    proc: subprocess.Popen[bytes]
    #: The cell's own data and recordings folders (``data/cells/<cell>``,
    #: ``recordings/<cell>``), where its services write.
    data_dir: Path
    recordings_dir: Path
    log_file: Path
    cell: str = keys.DEFAULT_CELL

    @property
    def endpoint(self) -> str:
        return endpoint(self.port)


#: ``lap up`` stops its services one by one (each up to STOP_TIMEOUT_S): give it time.
UP_STOP_TIMEOUT_S = 30.0


@contextlib.contextmanager
def lap_up_process(
    workdir: Path,
    *,
    port: int | None = None,
    env: Mapping[str, str] | None = None,
    services: Sequence[str] = (),
    args: Sequence[str] = (),
    timeout: float = 120.0,
    client_env: Mapping[str, str] | None = None,
    cell: str = keys.DEFAULT_CELL,
    data_root: Path | None = None,
) -> Iterator[Up]:
    """``lap up --cell CELL`` (services, supervised, and the router unless one answers on
    ``port``) for the duration of the block.

    Data, recordings and the log (``lap-up.log``) go under ``workdir``. ``services``
    names the tokens to wait for (default: every entry of ``lap_common.bus.registry.SERVICES``);
    ``args`` are extra ``lap up`` arguments (``--only NAME``, ``--secure``, ...);
    ``client_env`` the credentials to wait with (with ``--secure``: an operator's).
    ``data_root``: the data directory (default ``workdir/data``; cells started side by side
    share one for one secrets directory).
    """
    from lap_common.bus.registry import SERVICES  # the registry lap up itself starts

    port = port or free_port()
    workdir.mkdir(parents=True, exist_ok=True)
    data, recs, log_file = (
        data_root or workdir / "data",
        workdir / "recordings",
        workdir / "lap-up.log",
    )
    full_env = dict(env or {})
    full_env.update(LAP_DATA_DIR=str(data), LAP_RECORDINGS_DIR=str(recs))
    argv = lap_command("up", "--port", str(port), "--cell", cell, *args)
    proc = spawn(argv, full_env, log_file=log_file)
    try:
        wait_for_port(port, timeout=timeout, proc=proc)
        for name in services or [s.name for s in SERVICES]:
            wait_for_token(
                endpoint(port), keys.alive(name), timeout=timeout, proc=proc, env=client_env,
                cell=cell,
            )  # fmt: skip
        yield Up(port, proc, data / "cells" / cell, recs / cell, log_file, cell)
    finally:
        stop(proc, timeout=UP_STOP_TIMEOUT_S)


def wait_for_token(
    ep: str,
    token: str,
    timeout: float = 15.0,
    proc: subprocess.Popen[bytes] | None = None,
    *,
    env: Mapping[str, str] | None = None,
    cell: str | None = None,
) -> None:
    """Wait until the liveliness token ``token`` is visible through the router at ``ep``.

    ``env``: the client's credentials, if the router wants them (``credentials_env``);
    ``cell``: the cell ``token`` is in (default ``env``'s ``LAP_CELL``, else ``default``).
    """
    session = zenoh.open(client_config([ep], env=dict(env or {}), cell=cell))
    try:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if proc is not None and proc.poll() is not None:
                raise RuntimeError(f"process {proc.pid} exited with {proc.returncode}")
            if any(r.ok is not None for r in session.liveliness().get(token, timeout=0.5)):
                return
            time.sleep(0.05)
    finally:
        session.close()  # type: ignore[no-untyped-call]
    raise TimeoutError(f"no liveliness token {token} after {timeout:g} s")


# ------------------------------------------------------------------ supervision


@dataclass
class Child:
    """One supervised process: restarted with exponential back-off when it exits.

    ``secret_file``: a password file (readable by this process, not by the child) whose
    password the child gets on a pipe at every start (``LAP_ZENOH_PASSWORD_FD``), read
    afresh each time. ``user``: the system user the child runs as (needs root).
    """

    name: str
    argv: list[str]
    env: dict[str, str] = field(default_factory=dict)
    secret_file: Path | None = None
    user: OsUser | None = None
    proc: subprocess.Popen[bytes] | None = None
    started: float = 0.0
    restarts: int = 0
    backoff_s: float = 0.5
    next_start: float = 0.0

    MAX_BACKOFF_S = 30.0
    #: A child that ran this long before exiting restarts without delay growth.
    STABLE_S = 30.0

    def start(self) -> None:
        if self.secret_file is None:
            self.proc = spawn(self.argv, self.env, die_with_parent=True, user=self.user)
        else:
            with password_pipe(security.read_secret(self.secret_file)) as fd:
                env = {**self.env, security.PASSWORD_FD_VAR: str(fd)}
                self.proc = spawn(
                    self.argv, env, die_with_parent=True, pass_fds=(fd,), user=self.user
                )
        self.started = time.monotonic()
        log.info("started %s (pid %d): %s", self.name, self.proc.pid, " ".join(self.argv))

    def check(self, now: float) -> None:
        """Restart the child if it exited (after its back-off delay)."""
        if self.proc is None:
            if now >= self.next_start:
                self.start()
            return
        code = self.proc.poll()
        if code is None:
            return
        ran = now - self.started
        if ran >= self.STABLE_S:
            self.backoff_s = 0.5
        log.warning(
            "%s (pid %d) exited with %d after %.1f s; restarting in %.1f s",
            self.name, self.proc.pid, code, ran, self.backoff_s,
        )  # fmt: skip
        self.proc = None
        self.restarts += 1
        self.next_start = now + self.backoff_s
        self.backoff_s = min(self.backoff_s * 2.0, self.MAX_BACKOFF_S)

    def stop(self) -> None:
        if self.proc is not None:
            code = stop(self.proc)
            log.info("stopped %s (pid %d, exit %d)", self.name, self.proc.pid, code)
            self.proc = None


# ------------------------------------------------------------------ one role, one secret


@contextlib.contextmanager
def password_pipe(password: str) -> Iterator[int]:
    """A pipe holding ``password`` and its end of file: yields the read end to hand over.

    The whole password is written before the child starts (a pipe buffers 64 KiB, a
    password is 43 bytes) and our copy of the read end is closed when the block ends,
    so only the child can read it, once.
    """
    r, w = os.pipe()
    try:
        os.write(w, (password + "\n").encode())
    finally:
        os.close(w)
    try:
        yield r
    finally:
        os.close(r)


@dataclass(frozen=True)
class OsUser:
    """A system user a service runs as."""

    name: str
    uid: int
    gid: int
    #: Supplementary groups (``lap``).
    groups: tuple[int, ...] = ()


class UserSetupError(RuntimeError):
    """The service users or their directories cannot be set up."""


def _run(argv: list[str]) -> None:
    exe = shutil.which(argv[0]) or shutil.which(argv[0], path="/usr/sbin:/sbin")
    if exe is None:
        raise UserSetupError(f"{argv[0]} not found: cannot create the service users")
    out = subprocess.run([exe, *argv[1:]], capture_output=True, text=True, check=False)
    if out.returncode != 0:
        raise UserSetupError(f"{' '.join(argv)} failed: {out.stderr.strip() or out.returncode}")


def ensure_group(name: str) -> int:
    """The gid of system group ``name``, created (``groupadd --system``) if missing."""
    try:
        return grp.getgrnam(name).gr_gid
    except KeyError:
        _run(["groupadd", "--system", name])
        log.info("created system group %s", name)
        return grp.getgrnam(name).gr_gid


def ensure_os_user(name: str, group: str = security.OS_GROUP) -> OsUser:
    """System user ``name`` (own group, no home, no login shell), created if missing; its
    supplementary group is ``group`` (created if missing)."""
    extra = ensure_group(group)
    try:
        pw = pwd.getpwnam(name)
    except KeyError:
        nologin = next(
            (p for p in ("/usr/sbin/nologin", "/sbin/nologin") if Path(p).exists()), "/bin/false"
        )
        _run(["useradd", "--system", "--user-group", "--no-create-home",
              "--home-dir", "/nonexistent", "--shell", nologin, name])  # fmt: skip
        log.info("created system user %s", name)
        pw = pwd.getpwnam(name)
    return OsUser(name, pw.pw_uid, pw.pw_gid, (extra,))


def interpreter_paths() -> list[Path]:
    """What a service user must be able to read to run a service: the interpreter, the
    standard library, the installed packages (zenoh) and LAP itself."""
    import lap_common

    return [
        Path(sys.executable).resolve(),
        Path(os.__file__).resolve().parent,
        Path(str(zenoh.__file__)).resolve().parent,
        Path(lap_common.__file__).resolve().parent,
    ]


def service_users_possible() -> str | None:
    """None if ``lap up --secure`` can run the services as their own users here, else why
    not (not root; the interpreter or LAP unreadable by other users)."""
    if os.geteuid() != 0:
        return "not root"
    for what in interpreter_paths():
        blocked = _searchable_by_others(what)
        if blocked is not None:
            return f"{blocked} (on the way to {what}) is not searchable by others"
    return None


def _searchable_by_others(path: Path) -> Path | None:
    """The first directory on the way to ``path`` that others cannot enter, or None."""
    p = path.resolve()
    for d in (*reversed(p.parents), p):
        if d.exists() and not d.stat().st_mode & stat.S_IXOTH:
            return d
    return None


def prepare_service_users(
    roles: Sequence[str], data_dir: Path, recordings_dir: Path, *, python: bool = True
) -> dict[str, OsUser]:
    """Users and directories for services that each run as their own user (root only).

    For each role: the user :func:`lap_common.bus.security.os_user` and its home
    ``<data_dir>/home/<role>`` (0700, its own: caches). The learning service owns
    ``<data_dir>/skills``; the session's ``recordings_dir`` is writable by the group
    :data:`~lap_common.bus.security.OS_GROUP` (mode 1775: nobody removes another's
    file). ``<data_dir>/secrets`` stays root's (0700): no service reads any file in it.
    Raises :class:`UserSetupError` naming the directory the users cannot reach (with
    ``python``, the default: also the interpreter and LAP, which the services run on).
    """
    if os.geteuid() != 0:
        raise UserSetupError("separate service users need root")
    for what in interpreter_paths() if python else []:
        blocked = _searchable_by_others(what)
        if blocked is not None:
            raise UserSetupError(
                f"the service users cannot run {sys.executable}: {blocked} (on the way to "
                f"{what}) is not searchable by others (mode "
                f"{stat.S_IMODE(blocked.stat().st_mode):04o}); install Python and LAP where "
                "other users can read them, or run lap up --secure --same-user (no "
                "separation between the services)"
            )
    for d in (data_dir, recordings_dir):
        blocked = _searchable_by_others(d)
        if blocked is not None:
            raise UserSetupError(
                f"the service users cannot reach {d}: {blocked} is not searchable by others "
                f"(mode {stat.S_IMODE(blocked.stat().st_mode):04o}); chmod o+x {blocked}, use "
                "another LAP_DATA_DIR / LAP_RECORDINGS_DIR, or run lap up --secure --same-user"
            )
    users = {role: ensure_os_user(security.os_user(role)) for role in roles}
    lap_gid = ensure_group(security.OS_GROUP)
    for role, u in users.items():
        home = data_dir / "home" / role
        home.mkdir(parents=True, exist_ok=True)
        (data_dir / "home").chmod(0o755)
        chown_tree(home, u.uid, u.gid)
        home.chmod(0o700)
    if "learning" in users:
        skills = data_dir / "skills"
        skills.mkdir(parents=True, exist_ok=True)
        chown_tree(skills, users["learning"].uid, users["learning"].gid)
    os.chown(recordings_dir, 0, lap_gid)
    recordings_dir.chmod(0o1775)
    return users


def chown_tree(root: Path, uid: int, gid: int) -> None:
    """chown ``root`` and everything under it (symlinks themselves, never their targets)."""
    os.chown(root, uid, gid, follow_symlinks=False)
    for dirpath, dirnames, filenames in os.walk(root):
        for name in (*dirnames, *filenames):
            os.chown(os.path.join(dirpath, name), uid, gid, follow_symlinks=False)
