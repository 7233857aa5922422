"""compose.yaml and the Dockerfile: valid, and every command a real entry point."""

from __future__ import annotations

import importlib.util
import shutil
import subprocess
from pathlib import Path

import pytest
import yaml

from lap_common.cli import build_parser
from services import SERVICES

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def compose() -> dict:  # type: ignore[type-arg]
    data = yaml.safe_load((REPO / "compose.yaml").read_text())
    assert isinstance(data, dict)
    return data


def _lap_commands() -> set[str]:
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    return set(sub.choices)  # type: ignore[arg-type]


def test_every_service_command_is_a_real_entry_point(compose: dict) -> None:  # type: ignore[type-arg]
    lap_commands = _lap_commands()
    for name, svc in compose["services"].items():
        if name == "zenohd":
            continue
        cmd = svc["command"]
        if cmd[:2] == ["python", "-m"]:
            assert importlib.util.find_spec(cmd[2]) is not None, f"{name}: no module {cmd[2]}"
            assert (REPO / cmd[2].replace(".", "/") / "__main__.py").exists(), name
        else:
            assert cmd[0] == "lap", f"{name}: {cmd}"
            assert cmd[1] in lap_commands, f"{name}: lap has no sub-command {cmd[1]!r}"


def test_compose_runs_every_service_that_lap_up_runs(compose: dict) -> None:  # type: ignore[type-arg]
    in_compose = {
        svc["command"][2]
        for svc in compose["services"].values()
        if svc.get("command", [""])[0] == "python"
    }
    assert {entry.module for entry in SERVICES} <= in_compose


def test_host_networking_and_loopback_router(compose: dict) -> None:  # type: ignore[type-arg]
    for name, svc in compose["services"].items():
        assert svc.get("network_mode") == "host", name
    router = compose["services"]["zenohd"]
    assert router["image"].startswith("eclipse/zenoh:")
    assert router["image"].split(":")[1][0].isdigit(), "pin the zenohd tag"
    conf = (REPO / "config" / "zenoh-router.json5").read_text()
    assert "multicast: { enabled: false }" in conf
    assert '"127.0.0.1:8000"' in conf


def test_dockerfile_has_a_base_image_argument() -> None:
    text = (REPO / "Dockerfile").read_text()
    assert "ARG BASE_IMAGE=" in text
    assert "FROM ${BASE_IMAGE}" in text


def _docker_compose() -> bool:
    if shutil.which("docker") is None:
        return False
    for args in (["docker", "compose", "version"], ["docker", "info"]):
        if subprocess.run(args, capture_output=True, check=False).returncode != 0:
            return False
    return True


@pytest.mark.skipif(not _docker_compose(), reason="no Docker engine with compose here")
def test_compose_config_is_accepted_by_docker() -> None:
    out = subprocess.run(
        ["docker", "compose", "-f", str(REPO / "compose.yaml"), "config", "--quiet"],
        capture_output=True,
        text=True,
        check=False,
    )
    assert out.returncode == 0, out.stderr
