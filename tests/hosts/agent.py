"""What the multi-host test runs inside a test host (``ip netns exec HOST python -m
tests.hosts.agent ...``): the test's own process cannot reach a namespace's loopback.

- ``watch FILE``: append one JSON line per robot state (at most every 20 ms of wall time),
  execution result and learning event this host hears, until SIGINT/SIGTERM.
- ``ask KEY MESSAGE JSON``: one query (``MESSAGE`` a class of :mod:`lap_common.bus.messages`,
  ``JSON`` its fields); prints ``{"ok": true, "reply": ...}`` or ``{"ok": false, "error": ...,
  "s": seconds}`` on one line.

Both use the cell of ``LAP_CELL`` and the router on ``LAP_ZENOH_CONNECT``, as any client.
"""

from __future__ import annotations

import json
import signal
import sys
import threading
import time
from typing import Any

import zenoh

from lap_common.bus import keys
from lap_common.bus import messages as m
from lap_common.bus.runtime import NoReplyError, RemoteError, request
from lap_common.bus.zenoh_config import client_config

#: The reply class of each command message the test sends.
REPLIES: dict[str, type[Any]] = {
    "LearningCommand": m.LearningReply,
    "ProductionCommand": m.ProductionReply,
    "StopRequest": m.StopReply,
    "StatusRequest": m.StatusInfo,
}
STATE_EVERY_S = 0.02


def watch(path: str) -> int:
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    lock = threading.Lock()
    last_state = [0.0]
    out = open(path, "a", buffering=1)  # noqa: SIM115 (closed below, after the subscribers)

    def write(row: dict[str, Any]) -> None:
        with lock:
            out.write(json.dumps({"wall": time.time(), **row}) + "\n")

    def on_state(sample: zenoh.Sample) -> None:
        now = time.monotonic()
        if now - last_state[0] < STATE_EVERY_S:
            return
        last_state[0] = now
        st = m.decode(m.RobotState, sample.payload.to_bytes())
        write({"kind": "state", "mode": st.mode.value, "execution_id": st.execution_id,
               "progress": st.progress, "ee": list(st.ee_position)})  # fmt: skip

    def on_result(sample: zenoh.Sample) -> None:
        res = m.decode(m.ExecutionResult, sample.payload.to_bytes())
        write({"kind": "result", "execution_id": res.execution_id, "status": res.status,
               "message": res.message})  # fmt: skip

    def on_event(sample: zenoh.Sample) -> None:
        ev = m.decode(m.LearningEvent, sample.payload.to_bytes())
        write({"kind": "event", "event": ev.kind, "state": ev.state, "message": ev.message})

    with zenoh.open(client_config()) as s:
        subs = [
            s.declare_subscriber(keys.ROBOT_STATE, on_state),
            s.declare_subscriber(keys.ROBOT_EXECUTION_ALL, on_result),
            s.declare_subscriber(keys.LEARNING_EVENT, on_event),
        ]
        write({"kind": "ready"})
        while not stop.wait(0.1):
            pass
        for sub in subs:
            sub.undeclare()  # type: ignore[no-untyped-call]
    out.close()
    return 0


def ask(key: str, message: str, fields: str, timeout: float) -> int:
    cls = getattr(m, message)
    msg = cls.model_validate_json(fields)
    t0 = time.monotonic()
    with zenoh.open(client_config()) as s:
        try:
            reply = request(s, key, msg, REPLIES[message], timeout=timeout)
            row: dict[str, Any] = {"ok": True, "reply": reply.model_dump(mode="json")}
        except RemoteError as exc:
            row = {"ok": False, "error": str(exc), "code": exc.reply.code.value}
        except NoReplyError as exc:
            row = {"ok": False, "error": f"no reply: {exc}", "code": "no_reply"}
    row["s"] = round(time.monotonic() - t0, 3)
    print(json.dumps(row), flush=True)
    return 0


def main(argv: list[str]) -> int:
    if argv[:1] == ["watch"] and len(argv) == 2:
        return watch(argv[1])
    if argv[:1] == ["ask"] and len(argv) in (4, 5):
        return ask(argv[1], argv[2], argv[3], float(argv[4]) if len(argv) == 5 else 10.0)
    print(__doc__, file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
