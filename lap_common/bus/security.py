"""Access control for the Zenoh backbone: roles, the router's ACL, credentials.

Pure pieces, no Zenoh session: the router configuration builder
(:func:`lap_common.bus.zenoh_config.router_config` with ``secure=True``) and ``lap up
--secure`` / ``lap secure`` use them.

Roles
    One Zenoh user per service (``robot-sim``, ``speech``, ``learning``, ``executor``)
    and ``operator`` for the human's clients (the ``lap`` command line, ``lap demo``,
    ``lap mic``). The router authenticates each session with user/password
    (``transport/auth/usrpwd``, a dictionary file of ``user:password`` lines) and the
    ACL (``access_control``, default *deny*) grants each user only its flows.

The table
    :data:`GRANTS` says, for every row of :data:`lap_common.bus.keys.KEYS`, which roles
    *start* its traffic (pubsub: put; query: query; liveliness: hold the token) and
    which roles *take* it (pubsub: subscribe; query: serve; liveliness: observe).
    The key, its kind and its wildcard form come from ``keys.KEYS``; a key added
    there without a grant here fails at import.

Cells (issue 16)
    The policy is per cell: a role of cell ``a`` is the Zenoh user ``<role>@a``
    (:func:`user_name`; in the cell ``default`` plainly ``<role>``) and is granted its
    flows on ``lap/a/...`` only, so the operator of cell ``a`` cannot command cell ``b``.
    The router's ACL holds every cell whose users are in its dictionary
    (:func:`dictionary_cells`); one secrets directory (one dictionary) serves every cell.

Credentials
    :func:`init_secrets` writes a dictionary file and one password file per role
    (random, :mod:`secrets`) into a directory (default ``$LAP_DATA_DIR/secrets``),
    directory mode 0700, files 0600; :func:`read_secret` and :func:`read_dictionary`
    refuse a file that group or others can read.

One role, one secret (issue 17, V6)
    ``lap up --secure`` never lets a service near the secrets directory: it reads each
    service's password itself and hands it over on a pipe (:data:`PASSWORD_FD_VAR` names
    the descriptor; :func:`read_password_fd` reads it once and closes it), and, run as
    root, starts each service as its own system user :func:`os_user` (``lap-robot-sim``,
    ...), which can read no file of the secrets directory (root's, mode 0700) and cannot
    trace or read another service's memory (another user).
"""

from __future__ import annotations

import contextlib
import os
import re
import secrets
import stat
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from lap_common.bus import keys
from lap_common.bus.messages import is_name

OPERATOR = "operator"
#: The Zenoh users: one per service, in ``registry.SERVICES`` order, then the operator.
SERVICE_ROLES: tuple[str, ...] = ("robot-sim", "speech", "learning", "executor")
ROLES: tuple[str, ...] = (*SERVICE_ROLES, OPERATOR)
#: The library service's role and Zenoh user (one for every cell: it is no cell's).
LIBRARY_ROLE = "library"
#: Marker in :data:`GRANTS`: every role.
EVERYONE = "*"
#: Marker in :data:`GRANTS`: each role for the key with its own name (``alive/<role>``).
SELF = "<self>"


@dataclass(frozen=True)
class Grant:
    """Who may use one key of :data:`lap_common.bus.keys.KEYS`.

    ``starts``: pubsub → put; query → send the query; liveliness → hold the token.
    ``takes``: pubsub → subscribe (and receive); query → serve (declare the queryable,
    receive the query, reply); liveliness → observe (liveliness get and subscriber).
    Both hold role names, :data:`EVERYONE` or :data:`SELF`.
    """

    key: str
    starts: tuple[str, ...]
    takes: tuple[str, ...]

    @property
    def spec(self) -> keys.KeySpec:
        for spec in keys.KEYS:
            if spec.key == self.key:
                return spec
        raise KeyError(f"{self.key} is not in lap_common.bus.keys.KEYS")

    @property
    def pattern(self) -> str:
        """The key as a (cell-relative) key-expression: ``audio/<source>`` → ``audio/*``."""
        return key_pattern(self.key)


def key_pattern(key: str) -> str:
    """``robot/execution/<id>`` → ``robot/execution/*`` (placeholders are one chunk)."""
    return re.sub(r"<[a-z_]+>", "*", key)


_ROBOT_COMMANDERS = ("learning", "executor")

#: The policy, one row per key of :data:`lap_common.bus.keys.KEYS`.
GRANTS: tuple[Grant, ...] = (
    Grant(keys.ROBOT_STATE, ("robot-sim",), ("learning", "executor", OPERATOR)),
    Grant(keys.ROBOT_MODE, _ROBOT_COMMANDERS, ("robot-sim",)),
    Grant(keys.ROBOT_EXECUTE, _ROBOT_COMMANDERS, ("robot-sim",)),
    Grant("robot/execution/<id>", ("robot-sim",), ("learning", "executor", OPERATOR)),
    # safety: anyone authenticated may stop the robot
    Grant(keys.ROBOT_STOP, (EVERYONE,), ("robot-sim",)),
    Grant(keys.ROBOT_RECORD, _ROBOT_COMMANDERS, ("robot-sim",)),
    Grant(keys.OPERATOR_WRENCH, (OPERATOR,), ("robot-sim",)),
    Grant(keys.OPERATOR_SCRIPT, (OPERATOR,), ("robot-sim",)),
    Grant("audio/<source>", (OPERATOR,), ("speech",)),
    Grant(keys.SPEECH_COMMAND, ("speech",), ("learning", "executor", "robot-sim", OPERATOR)),
    Grant(keys.SPEECH_FEEDBACK, ("speech",), (OPERATOR,)),
    # the executor asks learning for the version it produces
    Grant(keys.LEARNING_COMMAND, (OPERATOR, "executor"), ("learning",)),
    Grant(keys.LEARNING_EVENT, ("learning",), ("executor", "speech", OPERATOR)),
    # learning forwards the voice command "produce" to the executor
    Grant(keys.PRODUCTION_COMMAND, (OPERATOR, "learning"), ("executor",)),
    Grant(keys.PRODUCTION_EVENT, ("executor",), (OPERATOR,)),
    # presence is public to every authenticated role: robot-sim stops a motion whose
    # commander goes away, the executor watches robot-sim
    Grant("alive/<service>", (SELF,), (EVERYONE,)),
    # a service may also ask its own status: its container's healthcheck (`lap health
    # <name>` in compose.yaml) runs with that service's credentials only
    Grant("status/<service>", (OPERATOR, SELF), (SELF,)),
    # the skill library (lap/library/..., outside the cells): a cell's learning service
    # publishes under its own cell only (<cell> is the querier's) and fetches any cell's
    # releases; its operator lists them; the library service serves them
    Grant("publish/<cell>/<skill>", ("learning",), (LIBRARY_ROLE,)),
    Grant("skills/<source>/<skill>", ("learning",), (LIBRARY_ROLE,)),
    Grant(keys.LIBRARY_INDEX, ("learning", OPERATOR), (LIBRARY_ROLE,)),
)

#: Roles that may subscribe to everything of their cell, ``lap/<cell>/**`` (monitoring,
#: recording).
WATCHERS: tuple[str, ...] = (OPERATOR,)
#: Every stream of a cell is under ``lap/<cell>/``: what a watcher subscribes to.
ALL_KEYS = "**"


def user_name(role: str, cell: str = keys.DEFAULT_CELL) -> str:
    """The Zenoh user of ``role`` in ``cell``: ``<role>@<cell>``, plainly ``<role>`` in the
    cell ``default`` (the users of a router without cells stay valid)."""
    keys.alive(role)  # a valid name
    return role if keys.check_cell(cell) == keys.DEFAULT_CELL else f"{role}@{cell}"


def parse_user(user: str) -> tuple[str, str] | None:
    """``robot-sim@a`` → ``("robot-sim", "a")``, ``operator`` → ``("operator", "default")``;
    a user that is no LAP role's → None."""
    role, sep, cell = user.partition("@")
    if role not in ROLES:
        return None
    if not sep:
        return role, keys.DEFAULT_CELL
    return (role, cell) if is_name(cell) else None


def dictionary_cells(users: Iterable[str]) -> tuple[str, ...]:
    """The cells that have users in a dictionary (``default`` first, always)."""
    found = {p[1] for p in map(parse_user, users) if p is not None}
    return (keys.DEFAULT_CELL, *sorted(found - {keys.DEFAULT_CELL}))


_missing = {s.key for s in keys.KEYS} - {g.key for g in GRANTS}
_extra = {g.key for g in GRANTS} - {s.key for s in keys.KEYS}
if _missing or _extra:  # pragma: no cover - a programming error, caught by any import
    raise RuntimeError(
        f"lap_common.bus.security.GRANTS and keys.KEYS disagree: no grant for {sorted(_missing)}, "
        f"grants for unknown keys {sorted(_extra)}"
    )


# ------------------------------------------------------------------ per-role capabilities


def _names(who: tuple[str, ...], role: str) -> bool:
    return role in who or EVERYONE in who or SELF in who


def _concrete(grant: Grant, who: tuple[str, ...], role: str, cell: str) -> str:
    """The key-expression ``role`` of ``cell`` uses for ``grant``: its own key for
    :data:`SELF`; always whole (``lap/<cell>/...``)."""
    if SELF in who and role not in who and EVERYONE not in who:
        return keys.in_cell(grant.pattern.replace("*", role), cell)
    return keys.in_cell(grant.pattern, cell)


@dataclass(frozen=True)
class Capabilities:
    """What one role of one cell may do, as whole key-expressions (sorted, no duplicates)."""

    role: str
    publish: tuple[str, ...]
    subscribe: tuple[str, ...]
    query: tuple[str, ...]
    #: Queryables it may declare and answer on.
    serve: tuple[str, ...]
    #: The (wildcard) queries it may receive: what it serves, as the querier may spell it.
    serve_patterns: tuple[str, ...]
    tokens: tuple[str, ...]
    observe: tuple[str, ...]
    cell: str = keys.DEFAULT_CELL


def _library_expr(grant: Grant, cell: str | None) -> str:
    """A library key as the role of ``cell`` may use it: ``<cell>`` is that cell (None:
    any, for the library service), every other placeholder any chunk."""
    key = grant.key if cell is None else grant.key.replace("<cell>", cell)
    return f"{keys.LIBRARY_NAMESPACE}/{key_pattern(key)}"


def _library_capabilities() -> Capabilities:
    """The library service: serves the library's keys, its own token and status."""
    serve = {_library_expr(g, None) for g in GRANTS if g.spec.space == keys.LIBRARY}
    status = f"{keys.LIBRARY_NAMESPACE}/{keys.status(LIBRARY_ROLE)}"
    return Capabilities(
        LIBRARY_ROLE,
        publish=(),
        subscribe=(),
        query=(status,),
        serve=tuple(sorted(serve | {status})),
        serve_patterns=tuple(sorted(serve | {f"{keys.LIBRARY_NAMESPACE}/status/*"})),
        tokens=(f"{keys.LIBRARY_NAMESPACE}/{keys.alive(LIBRARY_ROLE)}",),
        observe=(),
        cell=keys.LIBRARY,
    )


def capabilities(role: str, cell: str = keys.DEFAULT_CELL) -> Capabilities:
    """Read :data:`GRANTS` (and :data:`WATCHERS`) for one role of one cell (the library
    service, :data:`LIBRARY_ROLE`, is no cell's: ``cell`` is ignored)."""
    if role == LIBRARY_ROLE:
        return _library_capabilities()
    keys.check_cell(cell)
    if role not in ROLES:
        raise ValueError(f"unknown role {role!r} (roles: {', '.join(ROLES)}, {LIBRARY_ROLE})")
    sets: dict[str, set[str]] = {
        k: set()
        for k in ("publish", "subscribe", "query", "serve", "serve_patterns", "tokens", "observe")
    }
    for g in GRANTS:
        kind = g.spec.kind
        if g.spec.space == keys.LIBRARY:  # queries only, served by the library service
            if _names(g.starts, role):
                sets["query"].add(_library_expr(g, cell))
            continue
        starts, takes = _names(g.starts, role), _names(g.takes, role)
        if kind == "pubsub":
            if starts:
                sets["publish"].add(_concrete(g, g.starts, role, cell))
            if takes:
                sets["subscribe"].add(_concrete(g, g.takes, role, cell))
        elif kind == "query":
            if starts:
                sets["query"].add(_concrete(g, g.starts, role, cell))
            if takes:
                sets["serve"].add(_concrete(g, g.takes, role, cell))
                sets["serve_patterns"].add(keys.in_cell(g.pattern, cell))
        else:  # liveliness
            if starts:
                sets["tokens"].add(_concrete(g, g.starts, role, cell))
            if takes:
                sets["observe"].add(_concrete(g, g.takes, role, cell))
    if role in WATCHERS:
        sets["subscribe"] = {keys.in_cell(ALL_KEYS, cell)}
    return Capabilities(role, **{k: tuple(sorted(v)) for k, v in sets.items()}, cell=cell)


# ------------------------------------------------------------------ the ACL document

Flow = Literal["ingress", "egress"]


def _rule(
    rule_id: str, flows: Iterable[Flow], messages: Iterable[str], exprs: Iterable[str]
) -> dict[str, Any]:
    return {
        "id": rule_id,
        "permission": "allow",
        "flows": list(flows),
        "messages": list(messages),
        "key_exprs": sorted(set(exprs)),
    }


def role_rules(role: str, cell: str = keys.DEFAULT_CELL) -> list[dict[str, Any]]:
    """The ``access_control`` rules of one role of one cell (ids ``<user>/<what>``).

    Ingress is what the role's session sends the router, egress what the router sends
    it. A put crosses the publisher's ingress and the subscriber's egress; a query the
    querier's ingress and the queryable's egress, its reply the other way round. Two
    more are needed for the flows to work at all, found by experiment (zenoh 1.10):

    - a *declared publisher* sends nothing until the router tells it of a matching
      subscriber, so every role receives subscriber (and queryable) declarations on
      ``lap/<cell>/**``, egress; they reveal who listens in its cell, never data;
    - a rule matches when its key-expression *includes* the message's: a query on
      ``lap/<cell>/status/*`` reaches a service's queryable only if the service may
      receive ``lap/<cell>/status/*``, hence ``serve_patterns``.
    """
    c = capabilities(role, cell)
    user = LIBRARY_ROLE if role == LIBRARY_ROLE else user_name(role, cell)
    rules: list[dict[str, Any]] = []

    def add(
        what: str, flows: tuple[Flow, ...], messages: tuple[str, ...], exprs: tuple[str, ...]
    ) -> None:
        if exprs:
            rules.append(_rule(f"{user}/{what}", flows, messages, exprs))

    add("publish", ("ingress",), ("put",), c.publish)
    add("subscribe", ("ingress",), ("declare_subscriber",), c.subscribe)
    add("receive", ("egress",), ("put",), c.subscribe)
    add("query", ("ingress",), ("query",), c.query)
    add("receive-replies", ("egress",), ("reply",), c.query)
    add("serve", ("ingress",), ("declare_queryable", "reply"), c.serve)
    add("receive-queries", ("egress",), ("query",), c.serve_patterns)
    add("token", ("ingress",), ("liveliness_token",), c.tokens)
    add("observe", ("ingress",), ("liveliness_query", "declare_liveliness_subscriber"), c.observe)
    add("receive-tokens", ("egress",), ("liveliness_token",), c.observe)
    library = f"{keys.LIBRARY_NAMESPACE}/{ALL_KEYS}"
    if role == LIBRARY_ROLE:
        declarations: tuple[str, ...] = (library,)
    elif any(q.startswith(f"{keys.LIBRARY_NAMESPACE}/") for q in c.query):
        declarations = (keys.in_cell(ALL_KEYS, cell), library)
    else:
        declarations = (keys.in_cell(ALL_KEYS, cell),)
    add("declarations", ("egress",), ("declare_subscriber", "declare_queryable"), declarations)
    return rules


def acl_config(
    roles: Iterable[str] = ROLES,
    cells: Iterable[str] = (keys.DEFAULT_CELL,),
    library: bool = True,
) -> dict[str, Any]:
    """The router's ``access_control`` section: default deny, one subject per role and cell,
    and (``library``) the library service's, user :data:`LIBRARY_ROLE`.

    A session's subject is its authenticated user name (``usernames``), so a role of a
    cell is exactly a Zenoh user (:func:`user_name`). Anything not granted (another
    user, another cell, another key, ``delete``, the admin space ``@/**``) is denied.
    """
    users = [(role, cell, user_name(role, cell)) for cell in cells for role in roles]
    if library:
        users.append((LIBRARY_ROLE, keys.DEFAULT_CELL, LIBRARY_ROLE))
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": [r for role, cell, _ in users for r in role_rules(role, cell)],
        "subjects": [{"id": user, "usernames": [user]} for _, _, user in users],
        "policies": [
            {"id": user, "rules": [r["id"] for r in role_rules(role, cell)], "subjects": [user]}
            for role, cell, user in users
        ],
    }


def policy_table(cell: str = keys.DEFAULT_CELL) -> list[dict[str, Any]]:
    """The policy as rows (role, what it may do): for ``lap secure policy`` and the docs."""
    return [
        {
            "role": c.role,
            "user": user_name(c.role, cell),
            "publish": list(c.publish),
            "subscribe": list(c.subscribe),
            "query": list(c.query),
            "serve": list(c.serve),
            "liveliness": list(c.tokens),
            "observe": list(c.observe),
        }
        for c in (capabilities(role, cell) for role in ROLES)
    ]


# ------------------------------------------------------------------ credentials

#: The router's dictionary file (``user:password`` lines) in a secrets directory.
DICTIONARY_FILE = "users.txt"
#: The zenohd configuration ``lap secure init`` writes beside it (for compose).
ZENOHD_CONFIG_FILE = "zenohd.json5"
#: Where compose.secure.yaml mounts the secrets directory's files in the containers.
CONTAINER_SECRETS_DIR = "/run/lap-secrets"
#: Entropy of a generated password: 32 bytes, URL-safe base64 (never ``:`` or a newline).
PASSWORD_BYTES = 32


class SecretsError(ValueError):
    """A credentials file or directory is missing, malformed or not private."""


def password_file(directory: str | Path, role: str, cell: str = keys.DEFAULT_CELL) -> Path:
    """``<directory>/<user>.password`` (``robot-sim.password``, ``robot-sim@a.password``)."""
    # user_name validates role and cell: no "/" or ".." sneaks into the path
    return Path(directory) / f"{user_name(role, cell)}.password"


def default_secrets_dir(env: Mapping[str, str] | None = None) -> Path:
    """``LAP_SECRETS_DIR``, else ``$LAP_DATA_DIR/secrets`` (``LAP_DATA_DIR`` default ``data``)."""
    env = os.environ if env is None else env
    explicit = env.get("LAP_SECRETS_DIR")
    if explicit:
        return Path(explicit)
    return Path(env.get("LAP_DATA_DIR") or "data") / "secrets"


def new_password() -> str:
    """A random password (:func:`secrets.token_urlsafe`, 32 bytes of entropy)."""
    return secrets.token_urlsafe(PASSWORD_BYTES)


def check_private(path: str | Path) -> None:
    """Refuse ``path`` if group or others may read, write or enter it (mode & 0o077)."""
    p = Path(path)
    try:
        st = p.stat()
    except FileNotFoundError:
        raise SecretsError(f"{p} does not exist") from None
    except OSError as exc:
        raise SecretsError(f"{p}: {exc.strerror}") from None
    mode = stat.S_IMODE(st.st_mode)
    if mode & 0o077:
        want = "700" if stat.S_ISDIR(st.st_mode) else "600"
        raise SecretsError(
            f"{p} is accessible by group or others (mode {mode:04o}); "
            f"credentials must be private: chmod {want} {p}"
        )


def read_secret(path: str | Path) -> str:
    """The password in ``path`` (one line), after :func:`check_private`."""
    p = Path(path)
    check_private(p)
    try:
        text = p.read_text(encoding="utf-8").strip()
    except OSError as exc:
        raise SecretsError(f"{p}: {exc.strerror}") from None
    if not text or "\n" in text:
        raise SecretsError(f"{p}: expected one line with the password")
    return text


def read_dictionary(path: str | Path) -> dict[str, str]:
    """Parse a ``user:password`` dictionary file (private; blank lines ignored)."""
    p = Path(path)
    check_private(p)
    try:
        lines = p.read_text(encoding="utf-8").splitlines()
    except OSError as exc:
        raise SecretsError(f"{p}: {exc.strerror}") from None
    users: dict[str, str] = {}
    for n, line in enumerate(lines, 1):
        if not line.strip():
            continue
        user, sep, password = line.partition(":")
        if not sep or not user or not password:
            raise SecretsError(f"{p} line {n}: expected user:password")
        users[user] = password
    if not users:
        raise SecretsError(f"{p}: no user:password line")
    return users


def write_private(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` atomically, created with mode 0600 (never wider)."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o600)  # in case the umask was stricter than needed: exactly 0600
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def make_private_dir(directory: Path) -> None:
    """Create ``directory`` (and parents) with mode 0700; refuse an existing open one."""
    if directory.exists():
        if not directory.is_dir():
            raise SecretsError(f"{directory} is not a directory")
        check_private(directory)
        return
    try:
        directory.mkdir(mode=0o700, parents=True)
        os.chmod(directory, 0o700)
    except OSError as exc:
        raise SecretsError(f"cannot create {directory}: {exc.strerror}") from None


@dataclass(frozen=True)
class Secrets:
    """A secrets directory: the router's dictionary (every cell's users) and one password
    file per role of ``cell``."""

    directory: Path
    roles: tuple[str, ...] = ROLES
    cell: str = keys.DEFAULT_CELL

    @property
    def dictionary(self) -> Path:
        return self.directory / DICTIONARY_FILE

    def user(self, role: str) -> str:
        return user_name(role, self.cell)

    def password_file(self, role: str) -> Path:
        return password_file(self.directory, role, self.cell)

    def client_env(self, role: str) -> dict[str, str]:
        """The environment a process of ``role`` authenticates with."""
        return {
            "LAP_ZENOH_USER": self.user(role),
            "LAP_ZENOH_PASSWORD_FILE": str(self.password_file(role).resolve()),
        }

    def check(self) -> None:
        """Every file there and private, every role in the dictionary with its password."""
        check_private(self.directory)
        users = read_dictionary(self.dictionary)
        for role in self.roles:
            pw = read_secret(self.password_file(role))
            if users.get(self.user(role)) != pw:
                raise SecretsError(
                    f"{self.password_file(role)} does not match {self.user(role)} in "
                    f"{self.dictionary} (run `lap secure init --rotate`)"
                )


def init_secrets(
    directory: str | Path,
    roles: Iterable[str] = ROLES,
    *,
    rotate: bool = False,
    cell: str = keys.DEFAULT_CELL,
) -> Secrets:
    """Make ``directory`` a complete secrets directory for ``cell``; keep what is valid.

    A role whose password file is missing (or every role with ``rotate``) gets a new
    random password; the dictionary's lines of this cell's users are rewritten from the
    password files, other cells' lines are kept (one router serves every cell). Existing
    files must be private (0600, directory 0700) or :class:`SecretsError` is raised.
    """
    d = Path(directory)
    roles = tuple(roles)
    make_private_dir(d)
    passwords: dict[str, str] = {}
    for role in roles:
        f = password_file(d, role, cell)
        if f.exists() and not rotate:
            passwords[user_name(role, cell)] = read_secret(f)
        else:
            passwords[user_name(role, cell)] = new_password()
            write_private(f, passwords[user_name(role, cell)] + "\n")
    dictionary = d / DICTIONARY_FILE
    current = dictionary.read_text(encoding="utf-8") if dictionary.exists() else None
    others: dict[str, str] = {}
    if current is not None:
        others = {u: p for u, p in read_dictionary(dictionary).items() if u not in passwords}
    text = "".join(f"{user}:{pw}\n" for user, pw in {**others, **passwords}.items())
    if current != text:
        write_private(dictionary, text)
    s = Secrets(d, roles, cell)
    s.check()
    return s


# ------------------------------------------------------------------ one role, one secret

#: The environment variable naming the descriptor a process reads its password from.
PASSWORD_FD_VAR = "LAP_ZENOH_PASSWORD_FD"
#: The group of every service user (``lap up --secure`` as root): it may write the
#: session's recordings directory, nothing else.
OS_GROUP = "lap"
#: Longest password accepted on a descriptor, bytes (a generated one is 43).
MAX_PASSWORD_BYTES = 4096

_from_fd: dict[int, str] = {}


def os_user(role: str) -> str:
    """The system user a service of ``role`` runs as under ``lap up --secure`` as root."""
    keys.alive(role)  # a valid name
    return f"lap-{role}"


def read_password_fd(fd: int | str) -> str:
    """The password handed over on descriptor ``fd`` (one line), read once.

    The descriptor is read to its end and closed; the password is kept in this process
    only (never put into the environment), so later calls with the same number return it.
    """
    try:
        n = int(fd)
    except ValueError:
        raise SecretsError(f"{PASSWORD_FD_VAR}={fd!r}: not a file descriptor number") from None
    if n in _from_fd:
        return _from_fd[n]
    if n < 3:
        raise SecretsError(f"{PASSWORD_FD_VAR}={n}: not a descriptor a password is handed on")
    chunks: list[bytes] = []
    size = 0
    try:
        while chunk := os.read(n, MAX_PASSWORD_BYTES + 1):
            chunks.append(chunk)
            size += len(chunk)
            if size > MAX_PASSWORD_BYTES:
                raise SecretsError(f"{PASSWORD_FD_VAR}={n}: more than {MAX_PASSWORD_BYTES} bytes")
    except OSError as exc:
        raise SecretsError(f"{PASSWORD_FD_VAR}={n}: {exc.strerror}") from None
    finally:
        with contextlib.suppress(OSError):
            os.close(n)
    text = b"".join(chunks).decode("utf-8", errors="replace").strip()
    if not text or "\n" in text:
        raise SecretsError(f"{PASSWORD_FD_VAR}={n}: expected one line with the password")
    _from_fd[n] = text
    return text
