"""``lap bench reliability``: bad input, faults and load against a real ``lap up`` stack.

It starts ``lap up`` (router and the four services, robot-sim as fast as it can) on a
free port with its data in a temporary directory, and measures, in this order:

1. fuzz: every bad input of :mod:`lap_common.tools.reliability.fuzz` on every key (``--quick``:
   a sample per key), crashes, error replies, RSS growth per service;
2. load: 200 adaptation cycles offline (this process) and over Zenoh (the learning
   service), RSS growth after a warm-up; 10,000 voice commands and 10,000 status queries
   in a burst, commands lost; a slow subscriber on the robot's state, the robot's speed;
3. faults: a commanding process killed -9 mid-motion (how fast the robot stops); kill -9
   of each service (restart time); kill -9 of the learning service while it stores
   versions (acknowledged versions lost); router restarts (reconnect time per service).

Goals (issue 8): no crash, every bad input answered with an error naming it, no
acknowledged record lost, reconnection within 5 s, RSS growth at most 10 %, no command
lost in a burst, a slow subscriber does not slow the robot.
"""

from __future__ import annotations

import dataclasses
import os
import platform
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from lap_common.tools.reliability import SERVICE_NAMES, faults, fuzz, load
from lap_common.tools.supervisor import clean_env, lap_up_process

RECONNECT_GOAL_S = 5.0
GROWTH_GOAL = 0.10


def _say(text: str) -> None:
    print(f"[reliability] {text}", file=sys.stderr, flush=True)


def _p95(values: list[float]) -> float:
    if len(values) < 2:
        return values[0] if values else float("nan")
    return statistics.quantiles(values, n=20, method="inclusive")[-1]


def _cycles(c: load.Cycles) -> dict[str, Any]:
    return {"cycles": c.cycles, "warmup": c.warmup, "rss_warm_mb": round(c.rss_warm_mb, 1),
            "rss_end_mb": round(c.rss_end_mb, 1), "growth": round(c.growth, 4),
            "seconds": round(c.seconds, 1)}  # fmt: skip


def _burst(b: load.Burst) -> dict[str, Any]:
    return {"key": b.key, "sent": b.sent, "seconds": round(b.seconds, 2),
            "received": b.received, "dropped": b.dropped, "lost": b.lost}  # fmt: skip


def run(quick: bool = False) -> dict[str, Any]:
    env = clean_env()
    env.update(LAP_SESSION="bench-reliability", LAP_SIM_FAST="1")
    workdir = Path(tempfile.mkdtemp(prefix="lap-bench-reliability-"))
    out: dict[str, Any] = {
        "suite": "reliability",
        "quick": quick,
        "machine": {"python": platform.python_version(), "cpus": os.cpu_count()},
    }
    t0 = time.monotonic()
    try:
        _say(f"starting lap up in {workdir}")
        with lap_up_process(workdir, env=env) as up, faults.client(up.endpoint) as session:
            out["fuzz"] = _fuzz(session, quick)
            out["load"] = _load(session, up.endpoint, quick)
            out["faults"] = _faults(session, up.endpoint, quick)
    finally:
        shutil.rmtree(workdir, ignore_errors=True)
    out["seconds"] = round(time.monotonic() - t0, 1)
    return out


def _fuzz(session: Any, quick: bool) -> dict[str, Any]:
    per_key = 25 if quick else None
    _say(f"fuzz: {'25 cases' if quick else 'every case'} per key")
    rep = fuzz.run_fuzz(session, seed=0, per_key=per_key, progress=lambda s: _say(f"  {s}"))
    summary = rep.as_dict()
    return {
        "cases": rep.cases,
        "keys": len(rep.keys),
        "crashes": rep.crashes,
        "failures": len(rep.failures()),
        "problems": rep.problems(),
        "seconds": round(rep.seconds, 1),
        "per_key": summary.get("keys", []),
        "services": summary.get("services", []),
    }


def _load(session: Any, endpoint: str, quick: bool) -> dict[str, Any]:
    cycles = 60 if quick else 200
    _say(f"load: {cycles} adaptation cycles offline")
    offline = load.adapt_offline(cycles, warmup=20)
    _say(f"load: {cycles} adaptation cycles over Zenoh")
    online = load.adapt_over_zenoh(session, cycles, warmup=20)
    _say("load: 10,000 voice commands in a burst")
    speech = load.speech_command_burst(session, 10_000)
    _say("load: 10,000 status queries in a burst")
    queries = load.status_query_burst(session, "learning", 10_000)
    _say("load: a slow subscriber on the robot's state")
    slow = load.slow_subscriber(endpoint, seconds=3.0)
    return {
        "adapt_offline": _cycles(offline),
        "adapt_over_zenoh": _cycles(online),
        "speech_command_burst": _burst(speech),
        "status_query_burst": _burst(queries),
        "slow_subscriber": {
            "rate_alone_hz": round(slow.rate_alone_hz, 1),
            "rate_with_slow_hz": round(slow.rate_with_slow_hz, 1),
            "rtf_alone": round(slow.rtf_alone, 2),
            "rtf_with_slow": round(slow.rtf_with_slow, 2),
            "ratio": round(slow.ratio, 3),
            "slow_received": slow.slow_received,
        },
    }


def _faults(session: Any, endpoint: str, quick: bool) -> dict[str, Any]:
    _say("faults: a commanding process killed -9 mid-motion")
    owner = faults.owner_loss(endpoint)
    rounds = 1 if quick else 3
    restarts: dict[str, list[float]] = {n: [] for n in SERVICE_NAMES}
    for r in range(rounds):
        for name in SERVICE_NAMES:
            _say(f"faults: kill -9 {name} ({r + 1}/{rounds})")
            restarts[name].append(faults.kill_service(session, name).restart_s)
    kills = 2 if quick else 5
    _say(f"faults: kill -9 learning {kills} times while it stores versions")
    audit = faults.learning_kills(session, kills=kills)
    n_router = 2 if quick else 5
    reconnect: list[float] = []
    per_service: dict[str, list[float]] = {n: [] for n in SERVICE_NAMES}
    router_back: list[float] = []
    resumed = 0
    for i in range(n_router):
        _say(f"faults: router kill -9 and restart ({i + 1}/{n_router})")
        rr = faults.restart_router(endpoint)
        router_back.append(rr.router_back_s)
        for name, s in rr.reconnect_s.items():
            per_service[name].append(s)
            reconnect.append(s)
        resumed += rr.state_resumed
    return {
        "owner_loss": {
            "stop_latency_s": round(owner.stop_latency_s, 3),
            "status": owner.status,
            "message": owner.message,
            "executed_s": round(owner.executed_s, 2),
            "of_s": owner.duration_s,
        },
        "service_restart_s": {n: [round(v, 2) for v in vs] for n, vs in restarts.items()},
        "store": dataclasses.asdict(audit),
        "router": {
            "restarts": n_router,
            "router_back_s": [round(v, 2) for v in router_back],
            "reconnect_p95_s": round(_p95(reconnect), 3),
            "reconnect_max_s": round(max(reconnect), 3),
            "per_service_max_s": {n: round(max(v), 3) for n, v in per_service.items() if v},
            "state_resumed": f"{resumed}/{n_router}",
        },
    }


def format_table(res: dict[str, Any]) -> str:
    fz, ld, ft = res["fuzz"], res["load"], res["faults"]
    off, onl = ld["adapt_offline"], ld["adapt_over_zenoh"]
    sp, qb, slow = ld["speech_command_burst"], ld["status_query_burst"], ld["slow_subscriber"]
    ro, st = ft["router"], ft["store"]
    restart = ", ".join(f"{n} {max(v):.1f}" for n, v in ft["service_restart_s"].items())
    rows = [
        ("bad inputs tried", f"{fz['cases']} on {fz['keys']} keys", "every key"),
        ("crashes under fuzzing", f"{fz['crashes']}", "0"),
        ("bad inputs not refused with a named error", f"{fz['failures']}", "0"),
        ("RSS growth under fuzzing (first pass), MB", ", ".join(
            f"{sv['name']} {sv['rss_growth_bytes'] / 2**20:+.0f}" for sv in fz["services"]
            if sv.get("rss_growth_bytes") is not None), "bounded"),
        ("adaptation cycles offline: RSS growth",
         f"{off['growth']:+.1%} ({off['rss_warm_mb']:.0f} -> {off['rss_end_mb']:.0f} MB, "
         f"{off['cycles']} cycles)", "<= +10 %"),
        ("adaptation cycles over Zenoh: learning RSS growth",
         f"{onl['growth']:+.1%} ({onl['rss_warm_mb']:.0f} -> {onl['rss_end_mb']:.0f} MB, "
         f"{onl['cycles']} cycles)", "<= +10 %"),
        ("voice commands lost in a 10,000 burst",
         f"{sp['lost']} ({', '.join(f'{k} {v}' for k, v in sp['received'].items())} received; "
         f"sent in {sp['seconds']:.2f} s)", "0"),
        ("status queries unanswered in a 10,000 burst",
         f"{qb['lost']} (answered in {qb['seconds']:.1f} s)", "0"),
        ("robot speed with a slow subscriber",
         f"{slow['ratio']:.2f} x alone (rtf {slow['rtf_with_slow']:.1f} vs "
         f"{slow['rtf_alone']:.1f})",
         "not slowed"),
        ("commander killed -9: robot stopped after",
         f"{ft['owner_loss']['stop_latency_s'] * 1000:.0f} ms ({ft['owner_loss']['status']})",
         "stops"),
        ("kill -9 -> service back (max), s", restart, "restarted"),
        ("learning killed -9 while storing",
         f"{st['lost']} of {st['acknowledged']} acknowledged versions lost after {st['kills']} "
         f"kills; consistent {st['consistent']}", "0 lost"),
        ("router restart -> services back, p95 / max",
         f"{ro['reconnect_p95_s']:.2f} / {ro['reconnect_max_s']:.2f} s over {ro['restarts']} "
         f"restarts; state resumed {ro['state_resumed']}", "<= 5 s"),
    ]  # fmt: skip
    width = max(len(r[0]) for r in rows)
    lines = [f"lap bench reliability{' --quick' if res['quick'] else ''} "
             f"({res['seconds']:.0f} s, {res['machine']['cpus']} cpus)", ""]  # fmt: skip
    lines.append(f"{'measure':{width}}  {'result':60}  goal")
    for name, value, goal in rows:
        lines.append(f"{name:{width}}  {value:60}  {goal}")
    if fz["problems"]:
        lines += ["", "fuzz problems:"] + [f"  {p}" for p in fz["problems"][:20]]
    return "\n".join(lines)
