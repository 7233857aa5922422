"""Is there a Docker engine with compose here, and which images does it hold? (The compose
tests that run containers skip without one: CI machines have no engine.)"""

from __future__ import annotations

import shutil
import subprocess


def engine() -> bool:
    """``docker compose version`` and ``docker info`` both succeed."""
    if shutil.which("docker") is None:
        return False
    for args in (["docker", "compose", "version"], ["docker", "info"]):
        if subprocess.run(args, capture_output=True, check=False).returncode != 0:
            return False
    return True


#: Probed once per test process.
ENGINE = engine()


def has_image(name: str) -> bool:
    """The engine holds the image ``name`` (False without an engine)."""
    return (
        ENGINE
        and subprocess.run(
            ["docker", "image", "inspect", name], capture_output=True, check=False
        ).returncode
        == 0
    )
