"""The learning workflow's state table: state × command → step (and next state) or refusal.

The one place that says which command may run in which state. :func:`check` refuses a
command in the wrong state (naming the state, where the command is possible and what is
possible now) before anything changes; :func:`markdown` prints the table for the docs
(docs/learning.md and the README show it; a test checks they match this code).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import get_args

from lap_common.bus.messages import LearningState
from services.learning.errors import DomainError

STATES: tuple[LearningState, ...] = get_args(LearningState)
ANY = STATES


@dataclass(frozen=True)
class Row:
    """One command: where it comes from, the states it may run in, what it does, and the
    state after it (None: unchanged)."""

    command: str
    via: str
    states: tuple[LearningState, ...]
    effect: str
    next: LearningState | None = None


TABLE: tuple[Row, ...] = (
    Row("record", "query, voice", ("idle",),
        "robot in free-drive, robot records (the active skill again: its next L1, the "
        "history kept)", "recording"),
    Row("new-skill", "voice", ("idle",),
        "`record` of a new skill, the next free name (`skill`, `skill-2`, …), spoken back",
        "recording"),
    Row("stop-record", "query, voice", ("recording",),
        "recording = D1 → L1 learned, stored, published (`learned`)", "idle"),
    Row("learn", "query (D1 in it)", ("idle",), "D1 → L1 without the robot"),
    Row("run", "query, voice", ("idle",),
        "executes the current version in position mode (owner `learning`)", "running"),
    Row("impedance", "query, voice", ("running",),
        "impedance mode at `correction_speed`; the run goes on", "correcting"),
    Row("position", "query, voice", ("correcting",),
        "position mode; D2 = the run so far + the rest of L(n) → L(n+1) stored, published "
        "(`adapted`)", "finishing"),
    Row("(execution result)", "robot", ("running", "correcting", "finishing"),
        "the executed run is stored as a demonstration", "idle"),
    Row("accept", "query, voice", ("idle", "finishing"), "marks the current version accepted"),
    Row("undo", "query, voice", ("idle", "finishing"), "current = its parent"),
    Row("redo", "query", ("idle", "finishing"), "current = the version undone last"),
    Row("reset", "query, voice", ("idle", "finishing"),
        "start over: current = the L1 it descends from (redo returns)"),
    Row("adapt", "query (D2 in it)", ("idle",), "L(n) + D2 → L(n+1) without the robot"),
    Row("produce", "voice", ("idle",), "`ProductionCommand(run)` of the active skill"),
    Row("abort", "query; voice `halt`", ANY,
        "robot stop; recording or run dropped, nothing stored", "idle"),
    Row("status", "query, voice", ANY,
        "the active skill, its version, the state and what is possible now (`status` "
        "event; spoken back)"),
    Row("get, list, export", "query", ANY, "read the store"),
    Row("configure, delete, import", "query", ANY,
        "change the store (refused for the skill being run)"),
    Row("publish", "query", ANY,
        "an accepted version → the library shared by the cells, with its provenance"),
    Row("fetch", "query", ANY,
        "a library release → the store, checked as an import (refused for the skill "
        "being run)"),
)  # fmt: skip

#: command → its row (a row naming several commands serves each)
ROWS: dict[str, Row] = {c.strip(): r for r in TABLE for c in r.command.split(",")}
ROWS["halt"] = ROWS["abort"]


class WrongStateError(DomainError):
    """A command in a state where it is not possible (nothing was changed)."""

    field = "command"


def possible(state: LearningState) -> list[str]:
    """The commands possible in ``state`` (queries and voice; not the robot's result)."""
    return [c for c, r in ROWS.items() if state in r.states and r.via != "robot"]


def voice_possible(state: LearningState) -> list[str]:
    """The voice commands possible in ``state``."""
    return [c for c in possible(state) if "voice" in ROWS[c].via and c != "abort"]


def check(state: LearningState, command: str) -> Row:
    """The row of ``command`` if it may run in ``state``, else :class:`WrongStateError`."""
    row = ROWS[command]
    if state not in row.states:
        raise WrongStateError(
            f"{command}: not possible while {state} (only when {' or '.join(row.states)}); "
            f"possible now: {', '.join(possible(state))}"
        )
    return row


def markdown() -> str:
    """The table as Markdown: one row per command, one column per state (→ the next
    state, = unchanged, — refused)."""
    head = ["command", "via", "effect", *STATES]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in TABLE:
        cells = [_cell(r, s) for s in STATES]
        name = r.command if r.command.startswith("(") else f"`{r.command}`"
        lines.append("| " + " | ".join([name, r.via, r.effect, *cells]) + " |")
    return "\n".join(lines) + "\n"


def _cell(row: Row, state: LearningState) -> str:
    if state not in row.states:
        return "—"
    return "=" if row.next in (None, state) else f"→ {row.next}"
