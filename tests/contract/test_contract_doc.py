"""docs/robot-driver.md says what lap_common/bus/keys.py and messages.py define."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
import zenoh

from lap_common.bus import keys
from lap_common.bus import messages as m
from tests.contract.driver import MAX_EXECUTION_S

DOC = (Path(__file__).resolve().parents[2] / "docs" / "robot-driver.md").read_text()
KIND = {"pubsub": "stream", "query": "query", "liveliness": "liveliness"}
# (zenoh's enums are not hashable: pairs)
CONGESTION = [(zenoh.CongestionControl.DROP, "drop"), (zenoh.CongestionControl.BLOCK, "block")]
PRIORITY = [
    (zenoh.Priority.REAL_TIME, "**real-time**"),
    (zenoh.Priority.INTERACTIVE_HIGH, "interactive-high"),
    (zenoh.Priority.INTERACTIVE_LOW, "interactive-low"),
    (zenoh.Priority.DATA_HIGH, "data-high"),
    (zenoh.Priority.DATA, "data"),
]


def _word(pairs: list[tuple[object, str]], value: object) -> str:
    return next(word for v, word in pairs if v == value)


DRIVER_KEYS = [s for s in keys.KEYS if s.key.startswith("robot/")] + [
    s for s in keys.KEYS if s.key == keys.OPERATOR_WRENCH
]


@pytest.mark.parametrize("spec", DRIVER_KEYS, ids=lambda s: s.key)
def test_the_doc_lists_each_driver_key_with_its_message_and_qos(spec: keys.KeySpec) -> None:
    row = next((ln for ln in DOC.splitlines() if ln.startswith(f"| `{spec.full}` |")), None)
    assert row is not None, f"docs/robot-driver.md does not list {spec.full}"
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[1] == KIND[spec.kind], row
    message = spec.message if spec.reply is None else f"{spec.message} → {spec.reply}"
    assert cells[2] == message, row
    qos = cells[4]
    words = f"{_word(CONGESTION, spec.qos.congestion)}, {_word(PRIORITY, spec.qos.priority)}"
    assert qos.startswith(words), row
    assert ("express" in qos) == spec.qos.express, row


def test_the_doc_gives_the_limits_the_messages_and_the_robot_layer_enforce() -> None:
    assert f"`MAX_EXECUTION_S` = {MAX_EXECUTION_S:.0f} s" in DOC
    assert f"`MAX_SAMPLES` = {m.MAX_SAMPLES:,}" in DOC
    assert f"{m.MAX_DURATION_S:.0f} s" in DOC
    for limit in (m.MAX_STIFFNESS_N_M, m.MAX_ROT_STIFFNESS_NM_RAD):
        assert re.search(rf"≤ {limit:.0f} N", DOC), limit
