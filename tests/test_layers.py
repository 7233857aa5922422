"""The layers, enforced on the import graph.

From the bottom: ``lap_common.core`` (numerics) < ``lap_common.robot`` (the iiwa 14's
figures, kinematics and checks) < ``lap_common.bus`` (messages, keys, runtime, ...) <
``services`` (one package each) < ``lap_common.tools`` (CLI, benches, demo, ...). No
module imports a layer above its own, and no service imports another service; imports
inside functions count. And the services that plan or learn never load MuJoCo (only
robot-sim simulates).
"""

from __future__ import annotations

import ast
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LAYERS = {
    "lap_common.core": 0,
    "lap_common.robot": 1,
    "lap_common.bus": 2,
    "services": 3,
    "lap_common.tools": 4,
}
#: Known violations (importer, imported), each to be fixed and removed from here; the
#: list is empty when the tree keeps its layers.
#: Known violations, each with the reason it must stay (none today).
ALLOWED: set[tuple[str, str]] = set()


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _modules() -> dict[str, Path]:
    out = {}
    for top in ("lap_common", "services"):
        for path in sorted((ROOT / top).rglob("*.py")):
            out[_module_name(path)] = path
    return out


def _layer(module: str) -> int | None:
    """The layer of a project module (the root packages count as the bottom: they hold
    nothing but a docstring and a version), None for anything else."""
    if module in ("lap_common", "services"):
        return 0
    for prefix, layer in LAYERS.items():
        if module == prefix or module.startswith(prefix + "."):
            return layer
    return None


def _service(module: str) -> str | None:
    parts = module.split(".")
    return parts[1] if parts[0] == "services" and len(parts) > 1 else None


def _imports(module: str, path: Path, known: dict[str, Path]) -> set[str]:
    """The project modules ``module`` imports anywhere in its file (functions included)."""
    is_package = path.name == "__init__.py"
    package = module if is_package else module.rpartition(".")[0]
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")
                anchor = anchor[: len(anchor) - (node.level - 1)]
                base = ".".join([*anchor, base] if base else anchor)
            for alias in node.names:
                sub = f"{base}.{alias.name}"
                out.add(sub if sub in known else base)
    return {m for m in out if m.split(".")[0] in ("lap_common", "services")}


def _violations() -> list[tuple[str, str, str]]:
    known = _modules()
    found = []
    for module, path in known.items():
        mine = _layer(module)
        assert mine is not None, f"{module} belongs to no layer"
        for target in sorted(_imports(module, path, known)):
            theirs = _layer(target)
            if theirs is None:
                found.append((module, target, "imports a module of no layer"))
            elif theirs > mine:
                found.append((module, target, "imports a layer above its own"))
            elif mine == theirs == LAYERS["services"]:
                a, b = _service(module), _service(target)
                if a and b and a != b:
                    found.append((module, target, "imports another service"))
    return found


def test_no_module_imports_a_layer_above_its_own() -> None:
    found = [v for v in _violations() if (v[0], v[1]) not in ALLOWED]
    assert not found, "\n".join(f"{a} {why}: {b}" for a, b, why in found)


def test_the_allow_list_holds_only_live_violations() -> None:
    live = {(a, b) for a, b, _ in _violations()}
    assert live >= ALLOWED, f"fixed, remove from ALLOWED: {sorted(ALLOWED - live)}"


def test_the_check_sees_imports_inside_functions(tmp_path: Path) -> None:
    """(The walk must not be fooled by a deferred import.)"""
    path = tmp_path / "m.py"
    path.write_text(
        "def f():\n    from services.robot_sim import sim\n    import lap_common.tools\n"
    )
    known = {"services.robot_sim.sim": path, "lap_common.tools": path}
    got = _imports("lap_common.robot.m", path, known)
    assert got == {"services.robot_sim.sim", "lap_common.tools"}


def test_the_planning_and_learning_services_never_load_mujoco() -> None:
    code = (
        "import sys\n"
        "import services.executor.service, services.executor.__main__\n"
        "import services.learning.service, services.learning.__main__\n"
        "import lap_common.robot.checks, lap_common.robot.kinematics\n"
        "loaded = sorted(m for m in sys.modules if m.split('.')[0] == 'mujoco')\n"
        "assert not loaded, loaded\n"
        "print('ok')\n"
    )
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    done = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0 and done.stdout.strip() == "ok", done.stderr
