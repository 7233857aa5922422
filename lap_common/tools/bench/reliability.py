"""``lap bench reliability``: bad input, faults and load against a real ``lap up`` stack.

It starts ``lap up`` (router and the four services, robot-sim as fast as it can) on a
free port with its data in a temporary directory, and measures, in this order:

1. fuzz: every bad input of :mod:`lap_common.tools.reliability.fuzz` on every key (``--quick``:
   a sample per key), crashes, error replies, RSS growth per service;
2. load: 200 adaptation cycles offline (this process) and over Zenoh (the learning
   service), RSS growth after a warm-up; 10,000 voice commands and 10,000 status queries
   in a burst, commands lost; a slow subscriber on the robot's state, the robot's speed;
3. motion (issue 17, S1/S2, :mod:`lap_common.tools.reliability.motion`): a stop and the
   owner's death while a long motion is being checked or has been given up on (did
   anything start or move afterwards); the approach planned from the state at motion
   start (the reported arc attack, and a pre-empting variant);
4. faults: a commanding process killed -9 mid-motion (how fast the robot stops); kill -9
   of each service (restart time); kill -9 of the learning service while it stores
   versions (acknowledged versions lost); router restarts (reconnect time per service);
5. access (issue 17, V5, :mod:`lap_common.tools.reliability.logins`): on a separate
   ``lap router --secure``, operator logins while idle unauthenticated TCP connections
   hold the router (success rate, latency), below and beyond its documented bound.

Goals (issue 8): no crash, every bad input answered with an error naming it, no
acknowledged record lost, reconnection within 5 s, RSS growth at most 10 %, no command
lost in a burst, a slow subscriber does not slow the robot. Issue 17: nothing moves
after a stop or an owner's death; no approach nearer the base axis than 0.2 m; every
login succeeds beside 300 idle connections (the reported attack) and below the bound.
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

from lap_common.tools.demo.stack import DEMO_MAX_RATE
from lap_common.tools.reliability import SERVICE_NAMES, faults, fuzz, load, logins, motion
from lap_common.tools.supervisor import clean_env, lap_up_process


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
    out = {"key": b.key, "sent": b.sent, "seconds": round(b.seconds, 2),
           "received": b.received, "dropped": b.dropped, "lost": b.lost}  # fmt: skip
    if b.handled is not None:  # a query burst: what the service answered, what came back
        out.update(handled=b.handled, errors=b.errors)
    return out


def run(quick: bool = False) -> dict[str, Any]:
    env = clean_env()
    env.update(LAP_SESSION="bench-reliability", LAP_SIM_FAST="1",
               LAP_SIM_MAX_RATE=str(DEMO_MAX_RATE))  # fmt: skip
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
            _section(out, "motion", lambda: _motion(session, up.endpoint, quick))
            out["load"] = _load(session, up.endpoint, quick)
            _section(out, "faults", lambda: _faults(session, up.endpoint, quick))
        _section(out, "access", lambda: _access(workdir / "access", quick))
    finally:
        shutil.rmtree(workdir, ignore_errors=True)
    out["seconds"] = round(time.monotonic() - t0, 1)
    return out


def _section(out: dict[str, Any], name: str, fn: Any) -> None:
    """``out[name] = fn()``; a scenario that fails (a service too slow to answer on a
    loaded machine, ...) is reported as ``{"error": ...}`` and the other sections still run."""
    try:
        out[name] = fn()
    except (RuntimeError, TimeoutError, OSError) as exc:
        _say(f"{name}: failed: {exc}")
        out[name] = {"error": f"{type(exc).__name__}: {exc}"}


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


def _motion(session: Any, endpoint: str, quick: bool) -> dict[str, Any]:
    """S1 and S2 of issue 17 (--quick: the two 'being checked' cases, a short watch)."""
    watch = 3.0 if quick else 15.0
    cases: list[tuple[str, Any]] = [
        ("stop while the motion is checked",
         lambda: motion.s1_stop(session, stop_after_s=None, watch_s=watch,
                                name="stop while the motion is checked")),
        ("owner killed -9 while its motion is checked",
         lambda: motion.s1_owner_death(session, endpoint, kill_after_s=None, watch_s=watch,
                                       name="owner killed -9 while its motion is checked")),
    ]  # fmt: skip
    if not quick:
        cases += [
            ("stop 5 s after the request (the client gave up)",
             lambda: motion.s1_stop(session, watch_s=watch)),
            ("owner killed -9 2 s after the request",
             lambda: motion.s1_owner_death(session, endpoint, watch_s=watch)),
        ]  # fmt: skip
    s1 = []
    for label, fn in cases:
        _say(f"motion S1: {label}")
        s1.append(_case(fn))
    _say("motion S2: the arc, then B (approach from the state at motion start)")
    try:
        s2: dict[str, Any] = dataclasses.asdict(motion.s2_approach(session))
        s2["ok"] = motion.ApproachRun(
            [motion.ApproachCase(**c) for c in s2["cases"]], s2["arc_again"]
        ).ok
    except (TimeoutError, RuntimeError) as exc:
        s2 = {"error": str(exc), "ok": False}
    return {"s1": s1, "s2": s2}


def _case(fn: Any) -> dict[str, Any]:
    try:
        c = fn()
    except (TimeoutError, RuntimeError) as exc:
        return {"error": str(exc), "ok": False}
    out: dict[str, Any] = dataclasses.asdict(c)
    out["ok"] = c.ok
    out["moved_after_m"] = round(c.moved_after_m, 6)
    if c.result_latency_s is not None:
        out["result_latency_s"] = round(c.result_latency_s, 3)
    return out


def _access(workdir: Path, quick: bool) -> dict[str, Any]:
    """V5: logins beside idle unauthenticated connections on a secure router."""
    workdir.mkdir(parents=True, exist_ok=True)
    limits = logins.router_limits()
    counts = [300] if quick else [300, 1500, limits["accept_pending"] + 500]
    attempts = 5 if quick else 10
    rows = []
    with logins.secure_router(workdir) as router:
        base = logins.logins(router.endpoint, router.env(), attempts, interval_s=0.3)
        rows.append(_logins_row(0, base, None))
        for n in counts:
            _say(f"access V5: {attempts} logins beside {n} idle TCP connections")
            with logins.idle_flood("127.0.0.1", router.port, n) as flood:
                got = logins.logins(router.endpoint, router.env(), attempts, interval_s=0.5)
            rows.append(_logins_row(n, got, flood))
    return {"limits": limits, "login_timeout_s": 3.0, "runs": rows}


def _logins_row(n: int, got: logins.Logins, flood: logins.Flood | None) -> dict[str, Any]:
    return {
        "idle_connections": n,
        "held": None if flood is None else flood.min_open,
        "refused_by_router": None if flood is None else flood.closed_by_router,
        "attempts": got.attempts,
        "succeeded": got.succeeded,
        "success_rate": round(got.success_rate, 3),
        "median_s": None if not got.latencies_s else round(got.median_s, 4),
        "max_s": None if not got.latencies_s else round(got.max_s, 4),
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
    ]  # fmt: skip
    rows += _fault_rows(ft) + _motion_rows(res["motion"]) + _access_rows(res["access"])
    width = max(len(r[0]) for r in rows)
    lines = [f"lap bench reliability{' --quick' if res['quick'] else ''} "
             f"({res['seconds']:.0f} s, {res['machine']['cpus']} cpus)", ""]  # fmt: skip
    lines.append(f"{'measure':{width}}  {'result':60}  goal")
    for name, value, goal in rows:
        lines.append(f"{name:{width}}  {value:60}  {goal}")
    if fz["problems"]:
        lines += ["", "fuzz problems:"] + [f"  {p}" for p in fz["problems"][:20]]
    return "\n".join(lines)


def _failed(name: str, section: dict[str, Any]) -> list[tuple[str, str, str]]:
    return [(f"{name}: scenario failed", section["error"][:60], "")]


def _fault_rows(ft: dict[str, Any]) -> list[tuple[str, str, str]]:
    if "error" in ft:
        return _failed("faults", ft)
    ro, st = ft["router"], ft["store"]
    restart = ", ".join(f"{n} {max(v):.1f}" for n, v in ft["service_restart_s"].items())
    return [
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


def _motion_rows(mo: dict[str, Any]) -> list[tuple[str, str, str]]:
    if "error" in mo:
        return _failed("motion", mo)
    rows = []
    for c in mo["s1"]:
        if "error" in c:
            rows.append((f"S1 {c.get('name', '?')}", f"error: {c['error'][:50]}", "stops"))
            continue
        moved = "moved" if c["started_after"] or c["moved_after_m"] >= motion.STILL_M else "still"
        rows.append((
            f"S1 {c['name']}",
            f"{c['result']}; then {moved} for {c['watched_s']:.0f} s "
            f"({c['moved_after_m'] * 1000:.1f} mm)",
            "cancelled/stopped, still",
        ))  # fmt: skip
    s2 = mo["s2"]
    if "error" in s2:
        rows.append(("S2 approach from the state at start", f"error: {s2['error'][:50]}", ""))
        return rows
    for c in s2["cases"]:
        axis = "-" if c["min_axis_m"] != c["min_axis_m"] else f"{c['min_axis_m']:.3f} m"
        rows.append((f"S2 {c['name']}", f"{c['outcome']}; nearest base axis {axis}",
                     f">= {motion.BASE_CLEARANCE_M} m"))  # fmt: skip
    rows.append(("S2 the arc once more afterwards", s2["arc_again"][:60], "ok"))
    return rows


def _access_rows(ac: dict[str, Any]) -> list[tuple[str, str, str]]:
    if "error" in ac:
        return _failed("access", ac)
    lim = ac["limits"]
    rows = []
    for r in ac["runs"]:
        lat = (
            ""
            if r["median_s"] is None
            else (f", median {r['median_s'] * 1000:.0f} ms, max {r['max_s'] * 1000:.0f} ms")
        )
        goal = "all" if r["idle_connections"] < lim["accept_pending"] else "beyond the bound"
        rows.append((
            f"V5 logins beside {r['idle_connections']} idle TCP connections",
            f"{r['succeeded']}/{r['attempts']}{lat}",
            goal,
        ))  # fmt: skip
    return rows
