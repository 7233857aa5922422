"""Two (or N) cells in compose on one router (issue 16: "two cells run side by side ... in
compose"): compose.cells.yaml and compose.cells.secure.yaml, written by ``lap compose a b``
from compose.yaml and compose.secure.yaml.

The static tests read the files and run everywhere: the committed files are what the
generator writes, and per cell the structure holds (names, LAP_CELL, its own volumes, its
healthchecks, dependencies inside the cell, one router; with access control, the users
<role>@<cell>, each with its own password only, and the files ``lap secure init --cell``
writes). The engine test (skipped with the reason when no Docker engine, image or router
image is there) brings two cells up and shows that neither hears the other, and that the
one library of both answers.
"""

from __future__ import annotations

import copy
import json
import os
import subprocess
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import yaml

from lap_common.bus import keys, security
from lap_common.bus.registry import SERVICES
from lap_common.tools import compose_cells as cc
from lap_common.tools.cli import main
from tests.compose.docker import ENGINE, has_image

REPO = Path(__file__).resolve().parents[2]
CELLS = ("a", "b")
LAP = [e.name for e in SERVICES]


def _load(name: str) -> dict[str, Any]:
    data = yaml.safe_load((REPO / name).read_text())
    assert isinstance(data, dict)
    return data


@pytest.fixture(scope="module")
def base() -> dict[str, Any]:
    return _load("compose.yaml")


@pytest.fixture(scope="module")
def cells() -> dict[str, Any]:
    return _load("compose.cells.yaml")


@pytest.fixture(scope="module")
def secure_cells() -> dict[str, Any]:
    return _load("compose.cells.secure.yaml")


def test_the_committed_files_are_what_lap_compose_writes(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(REPO)  # lap compose reads ./compose.yaml
    for extra, name in (([], "compose.cells.yaml"), (["--secure"], "compose.cells.secure.yaml")):
        assert main(["compose", *CELLS, *extra, "--check", name]) == 0, name
    assert main(["compose", *CELLS]) == 0
    assert capsys.readouterr().out == (REPO / "compose.cells.yaml").read_text()


def test_check_names_a_stale_file(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    stale = tmp_path / "compose.cells.yaml"
    stale.write_text((REPO / "compose.cells.yaml").read_text().replace("robot-sim-b", "rs-b"))
    monkeypatch.chdir(REPO)
    assert main(["compose", *CELLS, "--check", str(stale)]) == 1
    err = capsys.readouterr().err
    assert "is not what compose.yaml gives" in err and "lap compose a b --out" in err


def test_one_router_and_every_service_once_per_cell(
    base: dict[str, Any], cells: dict[str, Any]
) -> None:
    per_cell = [n for n in base["services"] if n not in cc.FACTORY_SERVICES]
    assert set(LAP) <= set(per_cell) and {"session", "demo"} <= set(per_cell)
    assert set(cc.FACTORY_SERVICES) == {cc.ROUTER, "library"} <= set(base["services"])
    assert set(cells["services"]) == set(cc.FACTORY_SERVICES) | {
        f"{n}-{c}" for n in per_cell for c in CELLS
    }
    for name in cc.FACTORY_SERVICES:
        assert cells["services"][name] == base["services"][name]  # one, unchanged
    assert cells["name"] == cc.PROJECT != base["name"]  # its own project: its own volumes


def test_a_cell_s_service_is_compose_yaml_s_with_its_cell(
    base: dict[str, Any], cells: dict[str, Any]
) -> None:
    """Everything but the cell, the volumes and the dependencies is as in compose.yaml: the
    same image, command, healthcheck, restart policy, host networking."""
    for cell in CELLS:
        for name, svc in base["services"].items():
            if name in cc.FACTORY_SERVICES:
                continue
            mine = copy.deepcopy(cells["services"][f"{name}-{cell}"])
            assert mine["environment"].pop("LAP_CELL") == cell
            assert mine.pop("volumes") == [
                f"data-{cell}:/data", f"recordings-{cell}:/recordings", "cache:/cache"
            ], name  # fmt: skip
            deps = mine.pop("depends_on")
            want = svc["depends_on"] or {}  # session: [] (it needs nothing)
            assert (deps or {}) == {(d if d == cc.ROUTER else f"{d}-{cell}"): v
                                    for d, v in want.items()}, name  # fmt: skip
            theirs = {k: v for k, v in svc.items() if k not in ("volumes", "depends_on")}
            assert mine == theirs, name
            assert mine["network_mode"] == "host"


def test_a_cell_depends_on_its_own_services_and_the_router_only(cells: dict[str, Any]) -> None:
    for name, svc in cells["services"].items():
        if name in cc.FACTORY_SERVICES:
            continue
        cell = svc["environment"]["LAP_CELL"]
        for dep in svc.get("depends_on") or {}:
            assert dep == cc.ROUTER or dep.endswith(f"-{cell}"), (name, dep)
    demo_b = cells["services"]["demo-b"]
    assert demo_b["profiles"] == ["demo"] and demo_b["command"][:2] == ["lap", "demo"]
    assert {f"{n}-b" for n in LAP} <= set(demo_b["depends_on"])


def test_each_cell_has_its_own_volumes_and_healthchecks(cells: dict[str, Any]) -> None:
    assert set(cells["volumes"]) == {"cache", "library"} | {
        f"{v}-{c}" for v in ("data", "recordings") for c in CELLS
    }
    mounts: dict[str, set[str]] = {c: set() for c in CELLS}
    for name, svc in cells["services"].items():
        if name in cc.FACTORY_SERVICES:
            continue
        cell = svc["environment"]["LAP_CELL"]
        mounts[cell] |= {v.split(":")[0] for v in svc["volumes"]}
    assert mounts["a"] & mounts["b"] == {"cache"}  # nothing else shared between cells
    for cell in CELLS:
        for name in LAP:
            svc = cells["services"][f"{name}-{cell}"]
            # `lap health NAME` with LAP_CELL: it asks lap/<cell>/status/NAME
            assert svc["healthcheck"]["test"] == ["CMD", "lap", "health", name]
            assert svc["environment"]["LAP_CELL"] == cell
            assert svc["environment"]["LAP_SESSION_FILE"] == "/recordings/SESSION"


def test_the_secure_override_gives_each_cell_s_role_its_own_user(
    cells: dict[str, Any], secure_cells: dict[str, Any]
) -> None:
    base = _load("compose.secure.yaml")
    for name in cc.FACTORY_SERVICES:
        assert secure_cells["services"][name] == base["services"][name]
    assert set(secure_cells["services"]) <= set(cells["services"])
    for cell in CELLS:
        for name in [*LAP, "demo"]:
            svc = secure_cells["services"][f"{name}-{cell}"]
            role = name if name in security.ROLES else security.OPERATOR
            user = f"{role}@{cell}"
            pw = f"{security.CONTAINER_SECRETS_DIR}/{user}.password"
            assert svc["environment"] == {"LAP_ZENOH_USER": user, "LAP_ZENOH_PASSWORD_FILE": pw}
            (mount,) = svc["volumes"]  # only its own password, read-only
            assert mount.endswith(f"}}/{user}.password:{pw}:ro"), mount
            assert svc["user"] == base["services"][name]["user"]
        assert set(secure_cells["services"][f"session-{cell}"]) == {"user"}


def test_lap_secure_init_per_cell_writes_what_the_override_mounts(
    tmp_path: Path, secure_cells: dict[str, Any], capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "secrets"
    for cell in CELLS:  # as the file's header says: --library each time (made once, kept)
        assert main(["secure", "init", "--out", str(out), "--cell", cell, "--library"]) == 0
        # it says how to start these cells: the file of several cells, not compose.yaml
        said = capsys.readouterr().out
        assert "docker compose -f compose.cells.yaml -f compose.cells.secure.yaml up" in said
    mounted = {
        v.split("}/", 1)[1].split(":", 1)[0]
        for svc in secure_cells["services"].values()
        for v in svc.get("volumes", [])
    }
    assert mounted == {p.name for p in out.iterdir()}
    # the router's ACL holds both cells' users and the library's, each cell's granted its
    # own cell's keys and the library's (publishing under its own cell's name only)
    text = (out / security.ZENOHD_CONFIG_FILE).read_text()
    acl = json.loads(text[text.index("{") :])["access_control"]
    subjects = {s["id"] for s in acl["subjects"]}
    assert {f"{r}@{c}" for r in security.ROLES for c in CELLS} | {"library"} <= subjects
    rules = {r["id"]: r for r in acl["rules"]}
    for policy in acl["policies"]:
        _, _, cell = policy["id"].partition("@")
        if not cell:
            continue
        for rid in policy["rules"]:
            for k in rules[rid]["key_exprs"]:
                # its own cell's keys; in the shared library, publishing only as its cell
                library = f"{keys.LIBRARY_NAMESPACE}/"
                if k.startswith(library + "publish/"):
                    assert k == f"{library}publish/{cell}/*", (rid, k)
                else:
                    assert k.startswith((f"lap/{cell}/", library)), (rid, k)


def test_lap_compose_refuses_bad_cells(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(REPO)
    assert main(["compose", "a", "a"]) == 1
    assert "cell 'a' is named twice" in capsys.readouterr().err
    assert main(["compose", "a/b"]) == 1
    assert "not a valid cell name" in capsys.readouterr().err
    with pytest.raises(cc.CellsError, match="at least one"):
        cc.cells_compose(_load("compose.yaml"), [])


def test_n_cells(base: dict[str, Any]) -> None:
    doc = cc.cells_compose(base, ["a", "b", "line-3"])
    assert {s for s in doc["services"] if s.startswith("robot-sim-")} == {
        "robot-sim-a", "robot-sim-b", "robot-sim-line-3"
    }  # fmt: skip
    assert "recordings-line-3" in doc["volumes"]
    # YAML that parses back to the same document, with no anchors
    text = cc.dump(doc)
    assert "&id" not in text and "*id" not in text
    assert yaml.safe_load(text) == doc


# ------------------------------------------------------------------ with a Docker engine


stack = pytest.mark.skipif(
    not (ENGINE and has_image("lap:0.1.0") and (
        has_image("eclipse/zenoh:1.10.2") or os.environ.get("LAP_COMPOSE_OVERRIDE"))),
    reason="needs a Docker engine with compose, the image lap:0.1.0 and zenohd's "
    "(or LAP_COMPOSE_OVERRIDE)" if ENGINE else "no Docker engine with compose here",
)  # fmt: skip


def _dc(*args: str, timeout: float = 600) -> subprocess.CompletedProcess[str]:
    files = ["-f", str(REPO / "compose.cells.yaml")]
    if os.environ.get("LAP_COMPOSE_OVERRIDE"):
        files += ["-f", os.environ["LAP_COMPOSE_OVERRIDE"]]
    return subprocess.run(
        ["docker", "compose", "-p", "laptestcells", *files, *args],
        capture_output=True, text=True, check=False, timeout=timeout, cwd=REPO,
    )  # fmt: skip


@pytest.fixture
def two_cells_up() -> Iterator[None]:
    import socket

    with socket.socket() as s:
        if s.connect_ex(("127.0.0.1", 7447)) == 0:
            pytest.skip("127.0.0.1:7447 is in use here: the stack needs it (host networking)")
    try:
        out = _dc("up", "-d", "--wait", "--wait-timeout", "400", timeout=500)
        assert out.returncode == 0, out.stderr[-3000:]
        yield
    finally:
        _dc("--profile", "demo", "down", "-v", "--remove-orphans", timeout=120)


def _status() -> dict[tuple[str, str], dict[str, int]]:
    """``{(cell, name): counters}`` of every live service, from ``lap status --json`` run in
    cell a's learning container (it lists every cell)."""
    out = _dc("exec", "-T", "learning-a", "lap", "status", "--json")
    assert out.returncode == 0, out.stderr[-2000:]
    return {(r["cell"], r["name"]): r.get("counters", {})
            for r in json.loads(out.stdout)["services"]}  # fmt: skip


@stack
def test_two_cells_run_side_by_side_and_neither_hears_the_other(two_cells_up: None) -> None:
    before = _status()
    assert {(c, n) for c in CELLS for n in LAP} <= set(before), sorted(before)
    # a command in cell a (lap skills list: a learning/command query) reaches cell a's
    # learning service only
    listed = _dc("exec", "-T", "learning-a", "lap", "skills", "list", "--json")
    assert listed.returncode == 0, listed.stderr[-2000:]
    after = _status()
    key = "learning/command:received"
    assert after[("a", "learning")].get(key, 0) == before[("a", "learning")].get(key, 0) + 1
    assert after[("b", "learning")].get(key, 0) == before[("b", "learning")].get(key, 0) == 0
    # the one library of both cells is up (its healthcheck passed: up --wait) and answers
    # a cell's container in the library's space
    ps = _dc("ps", "--format", "{{.Service}}")
    assert [n for n in ps.stdout.split() if n.startswith("library")] == ["library"], ps.stdout
    lib = _dc("exec", "-T", "learning-b", "lap", "skills", "library", "--json")
    assert lib.returncode == 0, lib.stderr[-2000:]
    assert json.loads(lib.stdout) == {"releases": []}
