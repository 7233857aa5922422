"""Look at a run's recordings as a person would: open them in a Rerun viewer (headless, on
the CPU: Mesa's lavapipe Vulkan driver), show each tab of the blueprint they open with,
save a screenshot of it, and check that no view is blank.

A view is *blank* when fewer than :data:`BLANK_FRACTION` of its pixels differ from its
background colour (an empty Rerun view is a flat dark grey with a faint grid and a title:
0.2 % measured; the sparsest real view, a one-line document, 1.3 %), or when the viewer
reports that it failed to draw something in it.

``lap look DIR`` (the CLI) and the README's pictures (``scripts/screenshots.sh``) use
:func:`look`; the slow demo test asserts on it.
"""

from __future__ import annotations

import io
import subprocess
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

#: Fewer pixels than this fraction off the background colour: the view is blank.
BLANK_FRACTION = 0.005
#: How far (grey levels, 0-255) a pixel must be from the background colour to count.
OFF_TOLERANCE = 24
#: The timeline the views play on (lap_common.bus.recording.TIME).
TIMELINE = "time"


class LookError(RuntimeError):
    """The viewer could not be started or the recordings could not be opened."""


# ------------------------------------------------------------------ pure functions


def off_background(gray: NDArray[np.floating[Any]] | NDArray[np.integer[Any]]) -> float:
    """The fraction of pixels farther than :data:`OFF_TOLERANCE` grey levels from the
    most common one (the background). ``gray``: (H, W) grey levels 0-255."""
    a = np.asarray(gray)
    if a.ndim != 2 or a.size == 0:
        raise ValueError(f"want an (H, W) grey image, got shape {a.shape}")
    levels = np.clip(np.rint(a), 0, 255).astype(np.int64)
    background = int(np.argmax(np.bincount(levels.ravel(), minlength=256)))
    return float(np.mean(np.abs(levels - background) > OFF_TOLERANCE))


def png_gray(png: bytes) -> NDArray[np.float64]:
    """A PNG as (H, W) grey levels 0-255."""
    from PIL import Image

    with Image.open(io.BytesIO(png)) as im:
        return np.asarray(im.convert("L"), dtype=np.float64)


@dataclass(frozen=True)
class Tab:
    """One tab of a blueprint: its container's path, its name, the views in it (ids)."""

    container: str
    name: str
    views: tuple[str, ...]


def tabs_of(blueprint: dict[str, Any]) -> tuple[str | None, list[Tab]]:
    """The root Tabs container of a blueprint, as ``ViewerClient.get_blueprint`` reads
    it (entity path -> archetype -> fields), and its tabs with their views. (None, [one
    tab of every view]) when the root is not a Tabs container."""

    def container(path: str) -> dict[str, Any]:
        got: dict[str, Any] = blueprint.get(path, {}).get("ContainerBlueprint", {})
        return got

    def contents(path: str) -> list[str]:
        got = container(path).get("contents", [])
        return [got] if isinstance(got, str) else list(got)  # one child: a bare string

    def views_under(path: str) -> list[str]:
        if path.startswith("/view/"):
            return [path.removeprefix("/view/")]
        return [v for child in contents(path) for v in views_under(child)]

    root_id = blueprint.get("/viewport", {}).get("ViewportBlueprint", {}).get("root_container")
    if root_id is None:
        return None, []
    root = f"/container/{root_id}"
    c = container(root)
    if c.get("container_kind") != "Tabs":
        return None, [Tab(root, c.get("display_name", "views"), tuple(views_under(root)))]
    tabs = [
        Tab(child, container(child).get("display_name", child.rsplit("/", 1)[-1]),
            tuple(views_under(child)))
        for child in contents(root)
    ]  # fmt: skip
    return root, tabs


# ------------------------------------------------------------------ the viewer


@dataclass
class ViewLook:
    """What one view showed."""

    tab: str
    name: str
    kind: str
    off_background: float
    reports: list[str] = field(default_factory=list)

    @property
    def blank(self) -> bool:
        return self.off_background < BLANK_FRACTION

    @property
    def ok(self) -> bool:
        return not self.blank and not self.reports


@dataclass
class Look:
    """What the recordings showed: every view of every tab, the screenshots saved."""

    files: list[str]
    views: list[ViewLook]
    screenshots: list[str]
    seconds: float

    @property
    def problems(self) -> list[str]:
        out = []
        for v in self.views:
            if v.blank:
                out.append(f"{v.tab} / {v.name}: blank ({100 * v.off_background:.2f} % drawn)")
            out += [f"{v.tab} / {v.name}: {r}" for r in v.reports]
        return out

    def as_dict(self) -> dict[str, Any]:
        return {
            "files": self.files,
            "screenshots": self.screenshots,
            "seconds": round(self.seconds, 1),
            "views": [asdict(v) | {"blank": v.blank} for v in self.views],
            "problems": self.problems,
        }


def vulkan_available() -> bool:
    """Whether a Vulkan driver is installed (Mesa's lavapipe draws on the CPU)."""
    dirs = ("/usr/share/vulkan/icd.d", "/etc/vulkan/icd.d", "/usr/local/share/vulkan/icd.d")
    return any(Path(d).is_dir() and any(Path(d).glob("*.json")) for d in dirs)


def _connect(port: int, proc: subprocess.Popen[bytes], timeout_s: float) -> Any:
    """A ViewerClient of the viewer ``proc`` started on ``port``, once it answers."""
    from rerun.experimental import ViewerClient

    deadline = time.monotonic() + timeout_s
    while True:
        if proc.poll() is not None:
            raise LookError(
                f"the rerun viewer exited ({proc.returncode}) before it answered (is a Vulkan "
                "driver installed? apt-get install mesa-vulkan-drivers)"
            )
        try:
            client = ViewerClient.connect(f"rerun+http://127.0.0.1:{port}/proxy")
            client.get_state()
            return client
        except (ConnectionError, RuntimeError, OSError):
            if time.monotonic() > deadline:
                raise LookError(
                    f"the rerun viewer did not answer within {timeout_s:.0f} s"
                ) from None
            time.sleep(0.2)


def _safe(name: str) -> str:
    return "".join(ch if ch.isalnum() or ch in "-_." else "-" for ch in name).strip("-") or "tab"


def look(
    files: Sequence[Path],
    png_dir: Path | None = None,
    *,
    timeout_s: float = 120.0,
    settle_s: float = 1.5,
) -> Look:
    """Open ``files`` (the views file first, then the .rrd: ``rerun DIR/lap.rbl
    DIR/*.rrd``) in a headless viewer (rerun 0.41's: 1920x1080), and for each tab of the
    blueprint they open with: make it the active one, save a screenshot
    ``png_dir/<n>-<tab>.png`` (when ``png_dir`` is given), and measure each of its views.
    The time cursor is put at the end of the ``time`` timeline (the robot's whole pen
    trace on the plate)."""
    missing = [str(f) for f in files if not Path(f).is_file()]
    if missing:
        raise LookError(f"no such recording: {', '.join(missing)}")
    if not files:
        raise LookError("no recordings to look at")
    if not vulkan_available():
        raise LookError("no Vulkan driver: install Mesa's (apt-get install mesa-vulkan-drivers)")
    t0 = time.monotonic()
    from lap_common.tools.supervisor import free_port, stop
    from lap_common.tools.viewer import ViewerError, rerun_executable

    port = free_port()
    # the viewer opens the files itself, as `rerun FILE...` does for a person (a client's
    # `open` takes a different path: a blueprint file opened so is not applied)
    # `rerun` is a Python wrapper that runs the viewer binary as its child: its own process
    # group, stopped whole (stopping the wrapper alone left the viewer running, one per run)
    try:
        proc = subprocess.Popen(
            [rerun_executable(), "--headless", "--hide-welcome-screen", "--port", str(port),
             *[str(Path(f).resolve()) for f in files]],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
        )  # fmt: skip
    except (OSError, ViewerError) as exc:
        raise LookError(f"could not start a headless rerun viewer: {exc}") from exc
    try:
        client = _connect(port, proc, timeout_s)
        deadline = time.monotonic() + timeout_s
        while client.get_state().loading:
            if time.monotonic() > deadline:
                raise LookError(f"the viewer was still loading after {timeout_s:.0f} s")
            time.sleep(0.25)
        time.sleep(settle_s)  # the blueprints of the files that arrived last
        state = client.get_state()
        rec = next((r for r in state.recordings if r.store_id == state.active_recording), None)
        if rec is not None:
            end = next((t.end for t in rec.timelines if t.name == TIMELINE), None)
            if end is not None:
                client.set_time(TIMELINE, duration=end * 1e-9, play_state="paused")
        bp = client.get_blueprint()
        root, tabs = tabs_of(bp.blueprint)
        views: list[ViewLook] = []
        shots: list[str] = []
        if png_dir is not None:
            png_dir.mkdir(parents=True, exist_ok=True)
        for n, tab in enumerate(tabs, 1):
            if root is not None:
                doc = dict(bp.blueprint)
                doc[root] = {"ContainerBlueprint": {**doc[root]["ContainerBlueprint"],
                                                    "active_tab": tab.container}}  # fmt: skip
                client.set_blueprint(doc, of="recording")
            time.sleep(settle_s)
            if png_dir is not None:
                shot = png_dir / f"{n}-{_safe(tab.name)}.png"
                client.save_screenshot(str(shot.resolve()))
                shots.append(str(shot))
            info = {v.view_id.replace("-", ""): v for v in client.get_state().views}
            for view_id in tab.views:
                v = info.get(view_id.replace("-", ""))
                reports = [f"{r.severity}: {r.summary}" for r in (v.reports if v else [])]
                try:
                    drawn = off_background(png_gray(client.take_screenshot(view_id)))
                except ConnectionError as exc:  # e.g. a view in a tab nested out of sight
                    drawn, reports = 0.0, [*reports, f"not on screen ({exc})".splitlines()[0]]
                views.append(ViewLook(tab=tab.name, name=v.name if v else view_id,
                                      kind=v.view_class if v else "?", off_background=drawn,
                                      reports=reports))  # fmt: skip
        return Look([str(f) for f in files], views, shots, time.monotonic() - t0)
    finally:
        stop(proc, timeout=10)  # the group: the wrapper and the viewer


def format_look(result: Look) -> str:
    """A table a person reads: every view, how much of it is drawn, and the problems."""
    lines = [f"{'tab':14s} {'view':58s} {'drawn':>7s}  state"]
    for v in result.views:
        state = "BLANK" if v.blank else ("reports: " + "; ".join(v.reports) if v.reports else "ok")
        lines.append(f"{v.tab[:14]:14s} {v.name[:58]:58s} {100 * v.off_background:6.1f}%  {state}")
    lines.append("")
    lines += [f"screenshot: {s}" for s in result.screenshots]
    n_bad = len({(p.split(" / ")[0], p) for p in result.problems})
    verdict = "every view drawn" if not result.problems else f"{n_bad} problem(s)"
    lines.append(f"{len(result.views)} views in {result.seconds:.0f} s: {verdict}")
    return "\n".join(lines)
