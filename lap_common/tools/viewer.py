"""One Rerun viewer for a whole run: reuse the one on 127.0.0.1:PORT, or start it.

``lap up --rerun-viewer`` and ``lap demo --rerun-viewer`` call :func:`ensure_viewer` and
hand its URL to every service as ``LAP_RERUN_CONNECT``: each service then streams to that
viewer in addition to its ``.rrd`` file (:func:`lap_common.bus.recording.open_recording`).
The viewer is the native ``rerun`` next to this interpreter (the rerun-sdk wheel's), bound
to 127.0.0.1 only (rerun's own default binds every interface), in its own session: it
stays open after the stack stops, so the run can still be looked at; close its window to
end it.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

from lap_common.tools.supervisor import port_open

#: Rerun's default viewer port (``rerun`` and ``rr.spawn`` use it).
DEFAULT_PORT = 9876


class ViewerError(RuntimeError):
    """No viewer could be started (no display, no rerun executable, it exited)."""


def viewer_url(port: int = DEFAULT_PORT) -> str:
    return f"rerun+http://127.0.0.1:{port}/proxy"


def rerun_executable() -> str:
    """The ``rerun`` CLI of the rerun-sdk this interpreter imports (else the one on PATH)."""
    beside = Path(sys.executable).parent / "rerun"
    if beside.exists():
        return str(beside)
    found = shutil.which("rerun")
    if found is None:
        raise ViewerError("no `rerun` executable (install rerun-sdk: scripts/setup.sh)")
    return found


def viewer_argv(port: int) -> list[str]:
    return [
        rerun_executable(),
        "--bind", "127.0.0.1",
        "--port", str(port),
        "--expect-data-soon",
        "--hide-welcome-screen",  # the welcome screen fetches examples from the internet
    ]  # fmt: skip


def has_display(env: dict[str, str] | None = None) -> bool:
    env = dict(os.environ if env is None else env)
    if sys.platform != "linux":
        return True
    return bool(env.get("DISPLAY") or env.get("WAYLAND_DISPLAY") or env.get("WAYLAND_SOCKET"))


def ensure_viewer(
    port: int = DEFAULT_PORT, *, log_file: Path | None = None, timeout_s: float = 20.0
) -> tuple[str, int | None]:
    """``(url, pid)``: the viewer on 127.0.0.1:``port``, started unless one listens there
    (then ``pid`` is None: it is not ours)."""
    url = viewer_url(port)
    if port_open(port):
        return url, None
    if not has_display():
        raise ViewerError(
            "no display (DISPLAY / WAYLAND_DISPLAY unset) for a Rerun viewer window: start a "
            "viewer where there is one and pass --rerun-connect URL, or forward the port "
            f"(ssh -R {port}:127.0.0.1:{port}) to a machine running `rerun`"
        )
    out = subprocess.DEVNULL if log_file is None else open(log_file, "ab")  # noqa: SIM115
    try:
        proc = subprocess.Popen(  # its own session: Ctrl-C on the stack does not close it
            viewer_argv(port),
            stdin=subprocess.DEVNULL,
            stdout=out,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
    finally:
        if log_file is not None:
            out.close()  # type: ignore[union-attr]
    deadline = time.monotonic() + timeout_s
    while not port_open(port):
        if proc.poll() is not None or time.monotonic() > deadline:
            break
        time.sleep(0.05)
    # the viewer opens its port before its window: one that cannot open a window exits now
    time.sleep(0.5)
    if proc.poll() is not None or not port_open(port):
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        where = f" (log: {log_file})" if log_file is not None else ""
        raise ViewerError(f"the Rerun viewer did not start on 127.0.0.1:{port}{where}")
    return url, proc.pid
