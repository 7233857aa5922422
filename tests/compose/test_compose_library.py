"""The skill library in compose (issue 16 item 2): the service ``library`` of compose.yaml,
once in the files of several cells (like the router, not per cell), with its healthcheck,
its own volume and, with access control, its own user and only its own secret.

Static: the tests read the files (and run ``lap secure init``), no Docker engine.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
import yaml

from lap_common.bus import keys, security
from lap_common.tools import compose_cells as cc
from lap_common.tools.cli import main

REPO = Path(__file__).resolve().parents[2]
LIB = "library"
SECRETS_HINT = "${LAP_SECRETS_DIR:?run lap secure init --out DIR and set LAP_SECRETS_DIR=DIR}"
PASSWORD = f"{security.CONTAINER_SECRETS_DIR}/{security.LIBRARY_ROLE}.password"


def _load(name: str) -> dict[str, Any]:
    data = yaml.safe_load((REPO / name).read_text())
    assert isinstance(data, dict)
    return data


@pytest.fixture(scope="module")
def files() -> dict[str, dict[str, Any]]:
    return {n: _load(n) for n in ("compose.yaml", "compose.secure.yaml", "compose.cells.yaml",
                                  "compose.cells.secure.yaml")}  # fmt: skip


def _runs_the_library(svc: dict[str, Any]) -> bool:
    return bool(svc.get("command")) and svc["command"][-1] == "services.library"


def test_compose_yaml_runs_the_library_with_its_healthcheck(
    files: dict[str, dict[str, Any]],
) -> None:
    svcs = files["compose.yaml"]["services"]
    lib = svcs[LIB]
    assert LIB == keys.LIBRARY == security.LIBRARY_ROLE == cc.LIBRARY
    assert lib["command"] == ["python", "-m", "services.library"]
    assert lib["image"] == svcs["learning"]["image"] and lib["network_mode"] == "host"
    assert lib["restart"] == "unless-stopped"
    # healthy when it answers lap/library/status/library (lap health asks the library's
    # space for the name library, whatever the cell)
    check = lib["healthcheck"]
    assert check["test"] == ["CMD", "lap", "health", LIB]
    assert {k: v for k, v in check.items() if k != "test"} == {
        k: v for k, v in svcs["learning"]["healthcheck"].items() if k != "test"
    }
    # after a healthy router; no cell's session: it records nothing
    assert lib["depends_on"] == {"zenohd": {"condition": "service_healthy"}}
    assert keys.CELL_VAR not in lib["environment"]
    assert lib["environment"] == {"LAP_ZENOH_CONNECT": "tcp/127.0.0.1:7447",
                                  "LAP_DATA_DIR": "/data"}  # fmt: skip
    # no cell service waits for it: a cell works without the library (publish and fetch
    # then say to start it)
    assert not [n for n, s in svcs.items() if LIB in (s.get("depends_on") or {})]


def test_the_library_s_releases_are_in_its_own_volume(files: dict[str, dict[str, Any]]) -> None:
    base = files["compose.yaml"]
    # releases in /data/library (LibraryStore's $LAP_DATA_DIR/library) of the volume
    # library, which no cell mounts: no cell's skills in it, its releases in no cell's
    assert base["services"][LIB]["volumes"] == [f"{LIB}:/data"]
    assert LIB in base["volumes"]
    for doc in (base, files["compose.cells.yaml"]):
        for name, svc in doc["services"].items():
            if name != LIB:
                assert not any(v.startswith(f"{LIB}:") for v in svc.get("volumes", [])), name
    assert "chmod 1777 /data" in (REPO / "Dockerfile").read_text()  # writable as any uid


def test_the_library_is_once_in_the_files_of_several_cells(
    files: dict[str, dict[str, Any]],
) -> None:
    base, cells = files["compose.yaml"], files["compose.cells.yaml"]
    runs = [n for n, s in cells["services"].items() if _runs_the_library(s)]
    assert runs == [LIB]  # once, not library-a, library-b
    assert cells["services"][LIB] == base["services"][LIB]  # unchanged: no LAP_CELL
    assert list(cells["volumes"]).count(LIB) == 1
    assert not [v for v in cells["volumes"] if v.startswith(f"{LIB}-")]
    # and with any cells lap compose is given
    doc = cc.cells_compose(base, ["a", "b", "line-3"])
    assert [n for n, s in doc["services"].items() if _runs_the_library(s)] == [LIB]
    assert set(doc["volumes"]) >= {LIB, "cache"} and "library-line-3" not in doc["volumes"]


def test_secure_the_library_is_its_own_user_with_only_its_own_secret(
    files: dict[str, dict[str, Any]],
) -> None:
    secure, secure_cells = files["compose.secure.yaml"], files["compose.cells.secure.yaml"]
    lib = secure["services"][LIB]
    assert lib["environment"] == {"LAP_ZENOH_USER": security.LIBRARY_ROLE,
                                  "LAP_ZENOH_PASSWORD_FILE": PASSWORD}  # fmt: skip
    assert lib["volumes"] == [f"{SECRETS_HINT}/{security.LIBRARY_ROLE}.password:{PASSWORD}:ro"]
    assert lib["user"] == secure["services"]["learning"]["user"]  # the secrets' owner
    assert secure_cells["services"][LIB] == lib  # once, the same user (no cell's)
    assert [n for n in secure_cells["services"] if n.startswith(f"{LIB}")] == [LIB]
    # no other container has the library's password, nor the library another's
    for doc in (secure, secure_cells):
        for name, svc in doc["services"].items():
            if name != LIB:
                assert not any("/library.password" in v for v in svc.get("volumes", [])), name


def test_lap_secure_init_library_writes_what_the_library_mounts(tmp_path: Path) -> None:
    """``lap secure init --library`` (as the files' comments say): the library's password
    and a router ACL in which the user library may serve the library and ask its own
    status (its healthcheck, lap/library/status/library)."""
    import json

    out = tmp_path / "secrets"
    for cell in ("a", "b"):
        assert main(["secure", "init", "--out", str(out), "--cell", cell, "--library"]) == 0
    assert (out / f"{security.LIBRARY_ROLE}.password").is_file()
    text = (out / security.ZENOHD_CONFIG_FILE).read_text()
    acl = json.loads(text[text.index("{") :])["access_control"]
    assert security.LIBRARY_ROLE in {s["id"] for s in acl["subjects"]}
    (policy,) = [p for p in acl["policies"] if p["id"] == security.LIBRARY_ROLE]
    rules = {r["id"]: r for r in acl["rules"]}
    status = f"{keys.LIBRARY_NAMESPACE}/{keys.status(LIB)}"
    queries = {k for rid in policy["rules"] if rules[rid]["messages"] == ["query"]
               for k in rules[rid]["key_exprs"]}  # fmt: skip
    assert status in queries
    exprs = {k for rid in policy["rules"] for k in rules[rid]["key_exprs"]}
    assert all(k.startswith(f"{keys.LIBRARY_NAMESPACE}/") for k in exprs)  # no cell's keys
