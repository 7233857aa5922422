"""``lap bench bus``: the LAP backbone against raw Zenoh, measured in the same run.

A ``lap router`` subprocess on a free port carries everything. A server process
answers commands (LAP: typed queryables of :class:`lap_common.bus.runtime.Service`;
raw: a bare Zenoh queryable echoing fixed bytes of the same size); a publisher
process streams robot state at 1 kHz (LAP: validated :class:`RobotState` through the
runtime's queue and worker; raw: bytes of the same size with a packed timestamp);
this process is the client and subscriber. Latencies use the shared wall clock.

Goals: command query → reply p99 <= 2 ms; 1 kHz state stream p99 <= 1 ms, no sample
lost, p99 at most 1.5x raw Zenoh's; a 60 s, 1 kHz, 3-D trajectory round-trip
(encode, query through the router, validate and decode on the server, reply) <= 20 ms.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import platform
import struct
import threading
import time
from multiprocessing.synchronize import Event as MpEvent
from typing import Any

import numpy as np
import zenoh

from lap_common.bus import keys
from lap_common.bus import messages as m
from lap_common.bus.runtime import Service, request
from lap_common.bus.zenoh_config import client_config
from lap_common.core.trajectory import Trajectory
from lap_common.tools.supervisor import router_process

Q_LAP = keys.bench("cmd")
Q_RAW = keys.bench("cmd-raw")
T_LAP = keys.bench("traj")
T_RAW = keys.bench("traj-raw")
S_LAP = keys.bench("state")
S_RAW = keys.bench("state-raw")

GOAL_QUERY_P99_MS = 2.0
GOAL_STREAM_P99_MS = 1.0
GOAL_STREAM_OVERHEAD = 1.5
GOAL_TRAJECTORY_MS = 20.0
_HDR = struct.Struct("<qd")  # seq, send time


def _state(seq: int) -> m.RobotState:
    return m.RobotState(
        seq=seq,
        stamp_s=time.time(),
        mode=m.RobotMode.POSITION,
        q=(0.1, -0.2, 0.3, -1.2, 0.05, 0.8, 0.0),
        dq=(0.0,) * 7,
        tau=(1.0, 2.0, 3.0, 4.0, 0.5, 0.2, 0.1),
        ee_position=(0.5, 0.0, 0.3),
        ee_orientation=(1.0, 0.0, 0.0, 0.0),
        ee_velocity=(0.0, 0.0, 0.0),
        external_force=(0.0, 0.0, 0.0),
    )


def _trajectory() -> Trajectory:
    t = np.arange(60_000) / 1000.0
    y = np.stack([0.5 + 0.1 * np.sin(t), 0.1 * np.sin(2 * t), 0.3 + 0.0 * t], axis=1)
    return Trajectory(t, y, np.zeros(t.shape, dtype=bool))


# ------------------------------------------------------------------ child processes


def _server_main(endpoint: str, ready: MpEvent, stop: MpEvent) -> None:
    cfg = client_config([endpoint])
    with Service("bench-server", config=cfg) as svc:

        def on_mode(req: m.ModeRequest) -> m.ModeReply:
            return m.ModeReply(mode=req.mode, previous=m.RobotMode.POSITION)

        def on_exec(req: m.ExecuteRequest) -> m.ExecuteReply:
            traj = req.trajectory.trajectory
            return m.ExecuteReply(
                execution_id=req.execution_id,
                result_key=keys.robot_execution(req.execution_id),
                expected_duration_s=traj.duration_s,
            )

        svc.queryable(Q_LAP, m.ModeRequest, on_mode)
        svc.queryable(T_LAP, m.ExecuteRequest, on_exec, max_bytes=64 << 20)
        reply = m.encode(m.ModeReply(mode=m.RobotMode.IMPEDANCE, previous=m.RobotMode.POSITION))

        def raw(query: zenoh.Query) -> None:
            with query:
                query.reply(str(query.key_expr), reply)

        qa = svc.session.declare_queryable(Q_RAW, raw)
        qb = svc.session.declare_queryable(T_RAW, raw)
        ready.set()
        stop.wait()
        qa.undeclare()  # type: ignore[no-untyped-call]
        qb.undeclare()  # type: ignore[no-untyped-call]


def _publisher_main(endpoint: str, raw: bool, n: int, ready: MpEvent, go: MpEvent) -> None:
    cfg = client_config([endpoint])
    with Service("bench-publisher", config=cfg) as svc:
        pub = svc.publisher(S_LAP, m.RobotState, keys.TELEMETRY)
        size = len(m.encode(_state(0)))
        raw_pub = svc.session.declare_publisher(
            S_RAW,
            congestion_control=keys.TELEMETRY.congestion,
            priority=keys.TELEMETRY.priority,
            express=keys.TELEMETRY.express,
        )
        pad = b"x" * max(0, size - _HDR.size)
        ready.set()
        go.wait()
        t0 = time.perf_counter()
        for seq in range(n):
            target = t0 + seq * 1e-3
            delay = target - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            if raw:
                raw_pub.put(_HDR.pack(seq, time.time()) + pad)
            else:
                pub.put(_state(seq))
        time.sleep(0.2)
        raw_pub.undeclare()  # type: ignore[no-untyped-call]


# ------------------------------------------------------------------ measurements


def _pct(values: list[float]) -> dict[str, float]:
    a = np.asarray(values) * 1000.0
    return {
        "p50_ms": float(np.percentile(a, 50)),
        "p99_ms": float(np.percentile(a, 99)),
        "max_ms": float(a.max()),
    }


def _queries(session: zenoh.Session, n: int) -> dict[str, Any]:
    req = m.ModeRequest(mode=m.RobotMode.IMPEDANCE)
    payload = m.encode(req)
    lap: list[float] = []
    raw: list[float] = []
    for i in range(n + 20):
        t0 = time.perf_counter()
        request(session, Q_LAP, req, m.ModeReply, timeout=2.0)
        t1 = time.perf_counter()
        for r in session.get(Q_RAW, payload=payload, timeout=2.0):
            assert r.ok is not None
        t2 = time.perf_counter()
        if i >= 20:  # warm-up
            lap.append(t1 - t0)
            raw.append(t2 - t1)
    lp, rp = _pct(lap), _pct(raw)
    return {
        "n": n,
        "lap": lp,
        "raw": rp,
        "goal_p99_ms": GOAL_QUERY_P99_MS,
        "ok": lp["p99_ms"] <= GOAL_QUERY_P99_MS,
    }


def _streams(endpoint: str, session: zenoh.Session, n: int, rounds: int) -> dict[str, Any]:
    """Raw and LAP streams, interleaved ``rounds`` times so both see the same machine load."""
    runs: dict[str, list[tuple[int, list[float]]]] = {"raw": [], "lap": []}
    for _ in range(rounds):
        for variant in ("raw", "lap"):
            runs[variant].append(_stream(endpoint, session, n, raw=variant == "raw"))
    out: dict[str, Any] = {}
    for variant, results in runs.items():
        received = sum(r for r, _ in results)
        per_round = [_pct(lats) for _, lats in results]
        pooled = _pct([x for _, lats in results for x in lats])
        out[variant] = {
            "sent": n * rounds,
            "received": received,
            "lost": n * rounds - received,
            # the median over rounds: one round disturbed by other work does not decide
            "p50_ms": float(np.median([r["p50_ms"] for r in per_round])),
            "p99_ms": float(np.median([r["p99_ms"] for r in per_round])),
            "max_ms": pooled["max_ms"],
            "p99_pooled_ms": pooled["p99_ms"],
            "p99_per_round_ms": [r["p99_ms"] for r in per_round],
        }
    return out


def _stream(endpoint: str, session: zenoh.Session, n: int, raw: bool) -> tuple[int, list[float]]:
    ctx = mp.get_context("spawn")
    ready, go = ctx.Event(), ctx.Event()
    lat: list[float] = []
    seqs: list[int] = []
    done = threading.Event()
    svc: Service | None = None
    sub: Any = None

    def record(seq: int, stamp: float) -> None:
        lat.append(time.time() - stamp)
        seqs.append(seq)
        if seq == n - 1:
            done.set()

    if raw:

        def on_raw(sample: zenoh.Sample) -> None:
            seq, stamp = _HDR.unpack_from(sample.payload.to_bytes())
            record(seq, stamp)

        sub = session.declare_subscriber(S_RAW, on_raw)
    else:
        svc = Service("bench-subscriber", config=client_config([endpoint])).open()
        svc.subscribe(S_LAP, m.RobotState, lambda msg, _k: record(msg.seq, msg.stamp_s))
    proc = ctx.Process(target=_publisher_main, args=(endpoint, raw, n, ready, go), daemon=True)
    proc.start()
    try:
        if not ready.wait(30.0):
            raise RuntimeError("the bench publisher did not start")
        time.sleep(0.3)  # let the subscription propagate
        go.set()
        done.wait(n / 1000.0 + 10.0)
        time.sleep(0.1)
    finally:
        proc.join(15.0)
        if proc.is_alive():
            proc.terminate()
            proc.join(5.0)
        if sub is not None:
            sub.undeclare()
        if svc is not None:
            svc.close()
    # the first 100 ms are warm-up (connections, caches); every sample counts for losses
    return len(set(seqs)), lat[100:] if len(lat) > 200 else lat


def _trajectories(session: zenoh.Session, repeat: int) -> dict[str, Any]:
    traj = _trajectory()
    lap: list[float] = []
    raw: list[float] = []
    enc: list[float] = []
    dec: list[float] = []
    size = 0
    for i in range(repeat + 2):
        t0 = time.perf_counter()
        req = m.ExecuteRequest(
            execution_id=f"bench-{i}",
            trajectory=m.TrajectoryMsg.from_trajectory(traj),
            owner="bench",
        )
        data = m.encode(req)
        t1 = time.perf_counter()
        reply = request(session, T_LAP, data, m.ExecuteReply, timeout=10.0)
        t2 = time.perf_counter()
        assert reply.execution_id == f"bench-{i}"
        for r in session.get(T_RAW, payload=data, timeout=10.0):
            assert r.ok is not None
        t3 = time.perf_counter()
        back = m.ExecuteRequest.from_bytes(data).trajectory.trajectory
        t4 = time.perf_counter()
        assert np.array_equal(back.y, traj.y)
        size = len(data)
        if i >= 2:
            lap.append(t2 - t0)
            raw.append(t3 - t2)
            enc.append(t1 - t0)
            dec.append(t4 - t3)
    lp = _pct(lap)
    return {
        "samples": traj.n,
        "payload_bytes": size,
        "repeat": repeat,
        "lap": lp,
        "raw": _pct(raw),
        "encode_ms": float(np.median(enc) * 1000.0),
        "decode_ms": float(np.median(dec) * 1000.0),
        "goal_ms": GOAL_TRAJECTORY_MS,
        "ok": lp["p99_ms"] <= GOAL_TRAJECTORY_MS,
    }


def run(quick: bool) -> dict[str, Any]:
    n_queries = 300 if quick else 2000
    n_state, rounds = (2000, 1) if quick else (5000, 3)
    n_traj = 5 if quick else 20
    ctx = mp.get_context("spawn")
    with router_process() as router:
        ready, stop = ctx.Event(), ctx.Event()
        server = ctx.Process(target=_server_main, args=(router.endpoint, ready, stop), daemon=True)
        server.start()
        session = zenoh.open(client_config([router.endpoint]))
        try:
            if not ready.wait(30.0):
                raise RuntimeError("the bench server did not start")
            time.sleep(0.3)
            queries = _queries(session, n_queries)
            trajectories = _trajectories(session, n_traj)
            streams = _streams(router.endpoint, session, n_state, rounds)
            raw_stream, lap_stream = streams["raw"], streams["lap"]
        finally:
            stop.set()
            server.join(15.0)
            if server.is_alive():
                server.terminate()
                server.join(5.0)
            session.close()  # type: ignore[no-untyped-call]
    overhead = lap_stream["p99_ms"] / raw_stream["p99_ms"] if raw_stream["p99_ms"] else 0.0
    stream = {
        "rate_hz": 1000,
        "lap": lap_stream,
        "raw": raw_stream,
        "overhead_p99": overhead,
        "overhead_p50": lap_stream["p50_ms"] / raw_stream["p50_ms"]
        if raw_stream["p50_ms"]
        else 0.0,
        "goal_p99_ms": GOAL_STREAM_P99_MS,
        "goal_overhead": GOAL_STREAM_OVERHEAD,
        "ok": lap_stream["p99_ms"] <= GOAL_STREAM_P99_MS
        and lap_stream["lost"] == 0
        and overhead <= GOAL_STREAM_OVERHEAD,
    }
    return {
        "suite": "bus",
        "quick": quick,
        "machine": {
            "python": platform.python_version(),
            "cpus": os.cpu_count(),
            # other work on the machine skews tails: the 1-minute load average at the end
            "load_1min": os.getloadavg()[0],
        },
        "query": queries,
        "stream": stream,
        "trajectory": trajectories,
        "ok": bool(queries["ok"] and stream["ok"] and trajectories["ok"]),
    }


def format_table(result: dict[str, Any]) -> str:
    q, s, t = result["query"], result["stream"], result["trajectory"]

    def row(name: str, lap: dict[str, float], raw: dict[str, float], goal: str, ok: bool) -> str:
        return (
            f"{name:<34} {lap['p50_ms']:>8.3f} {lap['p99_ms']:>8.3f} {raw['p50_ms']:>8.3f} "
            f"{raw['p99_ms']:>8.3f}  {goal:<22} {'ok' if ok else 'MISSED'}"
        )

    lines = [
        f"{'case (ms)':<34} {'lap p50':>8} {'lap p99':>8} {'raw p50':>8} {'raw p99':>8}  goal",
        row("command query -> reply", q["lap"], q["raw"], f"p99 <= {q['goal_p99_ms']:g}", q["ok"]),
        row(
            f"1 kHz state stream (lost {s['lap']['lost']}/{s['raw']['lost']})",
            s["lap"],
            s["raw"],
            f"p99 <= {s['goal_p99_ms']:g}, x{s['overhead_p99']:.2f} raw",
            s["ok"],
        ),
        row(
            f"60 s trajectory ({t['payload_bytes'] / 1e6:.1f} MB)",
            t["lap"],
            t["raw"],
            f"<= {t['goal_ms']:g} (enc {t['encode_ms']:.1f}, dec {t['decode_ms']:.1f})",
            t["ok"],
        ),
    ]
    return "\n".join(lines)
