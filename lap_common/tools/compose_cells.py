"""Several robot cells in one compose project, on one router (issue 16).

``compose.yaml`` is one cell (``default``): the router ``zenohd``, the skill library
``library`` (``lap/library``, in no cell) and, around them, the cell's services
(``session``, ``robot-sim``, ``speech``, ``learning``, ``executor`` and the ``demo``). A
factory runs several cells on one router; Compose has no templating, so
:func:`cells_compose` writes the file of N cells from ``compose.yaml`` itself: the
factory's services (:data:`FACTORY_SERVICES`: the router and the library) once, and every
other service once per cell, as the same service with

- ``-<cell>`` appended to its name (``robot-sim-a``, ``demo-b``) and to the names of the
  services it depends on (the router and the library excepted: there is one of each);
- ``LAP_CELL=<cell>`` in its environment, so every key it uses is under ``lap/<cell>/``
  (Zenoh's session namespace) and its healthcheck, ``lap health <name>``, asks
  ``lap/<cell>/status/<name>``;
- the cell's own volumes: ``data-<cell>`` (its skill store) and ``recordings-<cell>``
  (its session file and its recordings, ``/recordings/<session>/``); the Vosk model
  cache and the library's releases (:data:`SHARED_VOLUMES`) stay one, since they hold no
  cell's data.

:func:`cells_secure_compose` does the same for ``compose.secure.yaml``: the Zenoh user of
a role in cell ``a`` is ``<role>@a`` (:func:`lap_common.bus.security.user_name`) and each
container gets only that user's password file. Both are pure functions over the parsed
files (dicts), so the tests check them without Docker; ``lap compose`` writes them.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from typing import Any

from lap_common.bus import keys, security

#: The router service: one for all cells.
ROUTER = "zenohd"
#: The skill library's service (``lap/library``, in no cell): one for all cells.
LIBRARY = keys.LIBRARY
#: The services of the factory, not of a cell: once in the file of several cells, unchanged.
FACTORY_SERVICES: tuple[str, ...] = (ROUTER, LIBRARY)
#: Named volumes every cell shares (no cell's data: the speech model's cache, the library's
#: releases).
SHARED_VOLUMES: tuple[str, ...] = ("cache", "library")
#: The project name of the file of several cells (its containers, volumes: lap-cells_*).
PROJECT = "lap-cells"

Compose = dict[str, Any]


class CellsError(ValueError):
    """Cells that cannot share one compose file, or a compose file this cannot read."""


def check_cells(cells: Sequence[str]) -> list[str]:
    """``cells`` as a list, each a valid cell name, none twice, at least one."""
    if not cells:
        raise CellsError("name at least one cell")
    out: list[str] = []
    for cell in cells:
        try:
            keys.check_cell(cell)
        except keys.CellError as exc:
            raise CellsError(str(exc)) from None
        if cell in out:
            raise CellsError(f"cell {cell!r} is named twice")
        out.append(cell)
    return out


def cell_service(name: str, cell: str) -> str:
    """The compose service ``name`` of ``cell``: ``robot-sim`` of ``a`` → ``robot-sim-a``."""
    return f"{name}-{cell}"


def cell_volume(name: str, cell: str) -> str:
    """A cell's own named volume: ``data`` of ``a`` → ``data-a``."""
    return f"{name}-{cell}"


def _services(doc: Compose, what: str) -> dict[str, Any]:
    services = doc.get("services")
    if not isinstance(services, dict) or ROUTER not in services:
        raise CellsError(f"{what}: expected a compose file with the services, {ROUTER} among them")
    return services


def _volume_mount(mount: str, cell: str, named: set[str]) -> str:
    """``data:/data`` → ``data-<cell>:/data`` for a named volume of the file; bind mounts
    and shared volumes unchanged."""
    source, sep, rest = mount.partition(":")
    if sep and source in named and source not in SHARED_VOLUMES:
        return f"{cell_volume(source, cell)}:{rest}"
    return mount


def _cell_copy(name: str, svc: dict[str, Any], cell: str, cell_names: set[str],
               named: set[str]) -> dict[str, Any]:  # fmt: skip
    out = copy.deepcopy(svc)
    env = out.get("environment")
    if isinstance(env, list):  # KEY=VALUE form
        env = dict(item.split("=", 1) if "=" in item else (item, None) for item in env)
    env = dict(env or {})
    env[keys.CELL_VAR] = cell
    out["environment"] = env
    if "volumes" in out:
        out["volumes"] = [
            _volume_mount(v, cell, named) if isinstance(v, str) else v for v in out["volumes"]
        ]
    deps = out.get("depends_on")
    if isinstance(deps, list):
        deps = {d: {"condition": "service_started"} for d in deps}
    if deps:
        out["depends_on"] = {
            (cell_service(d, cell) if d in cell_names else d): v for d, v in deps.items()
        }
    unknown = set(deps or {}) - cell_names - set(FACTORY_SERVICES)
    if unknown:
        raise CellsError(f"{name}: depends on {sorted(unknown)[0]!r}, not a service of the file")
    return out


def cells_compose(base: Compose, cells: Sequence[str]) -> Compose:
    """The compose file of ``cells`` on one router, from ``compose.yaml`` (parsed).

    Returns a new document: ``name`` :data:`PROJECT`, the :data:`FACTORY_SERVICES` of
    ``base`` as in ``base`` (the router, the library if ``base`` has it), every other
    service of ``base`` once per cell (in ``base``'s order, cell by cell) and the volumes:
    each named volume of ``base`` once per cell, the :data:`SHARED_VOLUMES` once.
    Top-level ``x-`` extension fields (the YAML anchors' sources) are left out: their
    contents are already in the services.
    """
    cells = check_cells(cells)
    services = _services(base, "compose.yaml")
    named = set(base.get("volumes") or {})
    cell_names = set(services) - set(FACTORY_SERVICES)
    out_services: dict[str, Any] = {
        name: copy.deepcopy(services[name]) for name in FACTORY_SERVICES if name in services
    }
    for cell in cells:
        for name, svc in services.items():
            if name in cell_names:
                out_services[cell_service(name, cell)] = _cell_copy(
                    name, svc, cell, cell_names, named
                )
    volumes: dict[str, Any] = {}
    for vol, spec in (base.get("volumes") or {}).items():
        if vol in SHARED_VOLUMES:
            volumes[vol] = copy.deepcopy(spec) if spec is not None else {}
    for cell in cells:
        for vol, spec in (base.get("volumes") or {}).items():
            if vol not in SHARED_VOLUMES:
                volumes[cell_volume(vol, cell)] = copy.deepcopy(spec) if spec is not None else {}
    return {"name": PROJECT, "services": out_services, "volumes": volumes}


def _user_file(text: str, role: str, cell: str) -> str:
    """``.../robot-sim.password`` → ``.../robot-sim@a.password`` (the cell's user's file)."""
    return text.replace(f"/{role}.password", f"/{security.password_file('', role, cell).name}")


def cells_secure_compose(secure: Compose, cells: Sequence[str]) -> Compose:
    """The access-control override of :func:`cells_compose`'s file, from
    ``compose.secure.yaml`` (parsed).

    The router's and the library's settings as in ``secure`` (the router's configuration
    and dictionary, written by ``lap secure init``, hold every cell's users and the
    library's, user ``library``, which is no cell's); every other service once per cell as
    in ``secure``, authenticating as the cell's user ``<role>@<cell>`` with only that
    user's password file mounted.
    """
    cells = check_cells(cells)
    services = _services(secure, "compose.secure.yaml")
    out: dict[str, Any] = {
        name: copy.deepcopy(services[name]) for name in FACTORY_SERVICES if name in services
    }
    for cell in cells:
        for name, svc in services.items():
            if name in FACTORY_SERVICES:
                continue
            mine = copy.deepcopy(svc)
            env = mine.get("environment") or {}
            role = env.get("LAP_ZENOH_USER")
            if role is not None:
                if role not in security.ROLES:
                    raise CellsError(f"{name}: LAP_ZENOH_USER {role!r} is not a LAP role")
                env["LAP_ZENOH_USER"] = security.user_name(role, cell)
                if "LAP_ZENOH_PASSWORD_FILE" in env:
                    env["LAP_ZENOH_PASSWORD_FILE"] = _user_file(
                        env["LAP_ZENOH_PASSWORD_FILE"], role, cell
                    )
                mine["volumes"] = [_user_file(v, role, cell) for v in mine.get("volumes", [])]
            out[cell_service(name, cell)] = mine
    return {"name": PROJECT, "services": out}


def header(cells: Sequence[str], secure: bool) -> str:
    """The comment at the top of a written file: what it is, how to use and remake it."""
    names = " ".join(cells)
    files = "-f compose.cells.yaml" + (" -f compose.cells.secure.yaml" if secure else "")
    first = cells[0] if cells else "a"
    source = "compose.secure.yaml" if secure else "compose.yaml"
    lines = [
        f"# Written by `lap compose {names}{' --secure' if secure else ''}` from {source}:",
        "# do not edit, write it again. Compose v2 (2.20 or later), like compose.yaml.",
        f"# Cells {', '.join(cells)} side by side on one router (zenohd) and one skill library",
        "# (library, lap/library): every other service of compose.yaml once per cell, named",
        "# <service>-<cell>, with LAP_CELL=<cell> (keys lap/<cell>/...) and the cell's own",
        "# volumes data-<cell> and recordings-<cell>.",
        "#",
        f"#   docker compose {files} up -d --wait",
        f"#   docker compose {files} run --rm demo-{first}   # the demo in cell {first}",
        f"#   docker compose {files} cp robot-sim-{first}:/recordings ./recordings/{first}",
        f"#   docker compose {files} run --rm demo-{first} lap skills publish NAME"
        "   # to the library",
    ]
    if secure:
        lines += [
            "#",
            "# Users <role>@<cell>, each container with only its own password file. First:",
            f"#   for c in {names}; do lap secure init --out ./secrets --cell $c --library; done",
            "#   (--library: the library's user, library, in no cell; made once, then kept)",
            "#   export LAP_SECRETS_DIR=$PWD/secrets LAP_UID=$(id -u) LAP_GID=$(id -g)",
        ]
    return "\n".join(lines) + "\n"


def dump(doc: Compose) -> str:
    """``doc`` as YAML in its own order, without anchors (every repeated value written out)."""
    import yaml

    class _NoAliases(yaml.SafeDumper):
        def ignore_aliases(self, data: Any) -> bool:
            return True

    text: str = yaml.dump(
        doc, Dumper=_NoAliases, sort_keys=False, default_flow_style=False, width=1000
    )
    return text
