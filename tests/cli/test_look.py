"""``lap look``'s logic in process: what counts as a blank view, the tabs of a blueprint as
the viewer reads it, which files it opens and the errors it gives. (The viewer itself is
driven by the slow demo test: tests/demo/test_demo.py.)"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from lap_common.bus import recording
from lap_common.tools import look
from lap_common.tools.cli import main
from lap_common.tools.cli.common import CommandError
from lap_common.tools.cli.look import files_of


def test_a_flat_panel_with_a_faint_grid_is_blank_and_a_drawn_curve_is_not() -> None:
    panel = np.full((200, 300), 18.0)
    panel[::40, :] = 30.0  # a grid 12 levels off the background: under the tolerance
    assert look.off_background(panel) == 0.0
    assert look.off_background(panel) < look.BLANK_FRACTION
    x = np.arange(300)
    panel[(100 + 60 * np.sin(x / 20)).astype(int), x] = 200.0  # one curve, 1 px wide
    panel[(101 + 60 * np.sin(x / 20)).astype(int), x] = 200.0
    assert look.off_background(panel) > look.BLANK_FRACTION
    with pytest.raises(ValueError, match="grey image"):
        look.off_background(np.zeros((2, 2, 3)))


def test_the_tabs_and_their_views_as_the_viewer_reads_a_blueprint() -> None:
    bp = {
        "/viewport": {"ViewportBlueprint": {"root_container": "r"}},
        "/container/r": {"ContainerBlueprint": {"container_kind": "Tabs",
                                                "contents": ["/container/a", "/container/b"]}},
        "/container/a": {"ContainerBlueprint": {"container_kind": "Vertical", "display_name":
                         "eight-1", "contents": ["/view/1", "/container/c"]}},
        "/container/c": {"ContainerBlueprint": {"container_kind": "Horizontal",
                                                "contents": ["/view/2", "/view/3"]}},
        # a container of one child names it bare, not in a list
        "/container/b": {"ContainerBlueprint": {"display_name": "robot", "contents": "/view/4"}},
    }  # fmt: skip
    root, tabs = look.tabs_of(bp)
    assert root == "/container/r"
    assert [(t.name, t.views) for t in tabs] == [("eight-1", ("1", "2", "3")),
                                                 ("robot", ("4",))]  # fmt: skip
    assert look.tabs_of({}) == (None, [])


def test_it_opens_the_views_file_first_then_the_recordings(tmp_path: Path) -> None:
    for name in ("speech.rrd", "executor.rrd", "learning.rrd"):
        (tmp_path / name).write_bytes(b"")
    assert files_of([tmp_path]) == [tmp_path / n for n in
                                    ("executor.rrd", "learning.rrd", "speech.rrd")]  # fmt: skip
    (tmp_path / "lap.rbl").write_bytes(b"")
    assert files_of([tmp_path])[0] == tmp_path / "lap.rbl"
    with pytest.raises(CommandError, match=r"no \.rrd files"):
        files_of([_empty(tmp_path)])
    with pytest.raises(CommandError, match="no such file or folder"):
        files_of([tmp_path / "missing.rrd"])


def _empty(tmp_path: Path) -> Path:
    d = tmp_path / "empty"
    d.mkdir()
    return d


def test_bad_input_is_named(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["look", str(tmp_path / "nope")]) == 1
    assert "nope: no such file or folder" in capsys.readouterr().err
    with pytest.raises(look.LookError, match="no recordings"):
        look.look([])


def test_the_views_file_is_replaced_whole(tmp_path: Path) -> None:
    first = recording.save_views(recording.default_blueprint(), session="s1", root=tmp_path)
    assert first == tmp_path / "s1" / "lap.rbl" and first.stat().st_size > 0
    again = recording.save_views(recording.blueprint_with([]), session="s1", root=tmp_path)
    assert again == first
    assert sorted(p.name for p in first.parent.iterdir()) == ["lap.rbl"]  # no temporary left
