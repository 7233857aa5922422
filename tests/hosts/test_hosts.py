"""Issue 16, item 3: several hosts. Two test hosts (network namespaces joined by a veth
pair, :mod:`tests.hosts.netns`), a router on each, peered with explicit endpoints:

    host a (10.77.0.1)                     host b (10.77.0.2)
    lap up --only robot-sim                lap up --only speech,learning,executor
      router-a  <---- tcp/10.77.0.1:7447 ----  router-b (--peer)
                                           lap demo, the test's clients

A demo trial runs across them; then, while the learning service on b runs a skill on the
robot on a, the cable is pulled and put back. The robot stops (its commander is gone) and
does not move again by itself; the learning service drops the run it cannot finish; what
was acknowledged before and during the cut is kept; commands that cannot cross the cut get
an error; and once the link is back every service sees every other, and a command from b
moves the robot on a again.
"""

from __future__ import annotations

import contextlib
import json
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from lap_common.bus import keys
from lap_common.bus import messages as m
from lap_common.core.examples import EightSpec, eight_demo
from lap_common.tools.cli import main
from lap_common.tools.supervisor import UP_STOP_TIMEOUT_S, clean_env, lap_command, spawn, stop
from tests.hosts import netns
from tests.hosts.netns import Host

REPO = Path(__file__).resolve().parents[2]
CELL = "line"
PORT = 7447
#: What runs where; lap status on either host must list all of it.
SERVICES_A = ("robot-sim",)
SERVICES_B = ("speech", "learning", "executor")
EVERYONE = {"router-a", "router-b", *SERVICES_A, *SERVICES_B}
#: robot-sim's pace while moving, simulated seconds per wall second: slow enough that the
#: 20 s eight runs for longer than a lease (3 s) plus the detection after the cut.
MAX_RATE = "2"


def _env(**extra: str) -> dict[str, str]:
    return {**clean_env(), "PYTHONPATH": str(REPO), "LAP_CELL": CELL, "LAP_SESSION": "",
            **extra}  # fmt: skip


def _run(host: Host, argv: list[str], timeout: float = 60.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run(host.command(argv), env=_env(), capture_output=True, text=True,
                          timeout=timeout, check=False)  # fmt: skip


def _status(host: Host) -> dict[str, str]:
    """``{name: status}`` of cell ``line`` as ``lap status`` on ``host`` sees it."""
    out = _run(host, lap_command("status", "--json", "--cell", CELL, "--timeout", "3"))
    if out.returncode != 0:
        return {}
    return {r["name"]: r["status"] for r in json.loads(out.stdout)["services"]}


def _everyone_ok(host: Host) -> bool:
    st = _status(host)
    return set(st) >= EVERYONE and all(st[n] == "ok" for n in EVERYONE)


def _ask(host: Host, key: str, message: str, fields: dict[str, Any], timeout: float = 10.0
         ) -> dict[str, Any]:  # fmt: skip
    argv = [sys.executable, "-m", "tests.hosts.agent", "ask", key, message, json.dumps(fields),
            str(timeout)]  # fmt: skip
    out = _run(host, argv, timeout=timeout + 60)
    assert out.returncode == 0, out.stderr[-2000:]
    row: dict[str, Any] = json.loads(out.stdout.strip().splitlines()[-1])
    return row


def _wait(cond: Callable[[], Any], timeout: float, what: str) -> Any:
    deadline = time.monotonic() + timeout
    while True:
        got = cond()
        if got:
            return got
        if time.monotonic() > deadline:
            raise AssertionError(f"not within {timeout:g} s: {what}")
        time.sleep(0.2)


def _rows(path: Path) -> list[dict[str, Any]]:
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.endswith("}")]


def _versions(host: Host) -> dict[str, list[int]]:
    got = _ask(host, keys.LEARNING_COMMAND, "LearningCommand", {"command": "list"})
    assert got["ok"], got
    return {s["skill"]: [v["version"] for v in s["versions"]] for s in got["reply"]["skills"]}


@contextlib.contextmanager
def _logs_on_failure(where: Path, lines: int = 40) -> Iterator[None]:
    """A failed assertion also shows the last ``lines`` of each log under ``where`` and the
    watchers' last events: what each host's services said when the wait ran out."""
    try:
        yield
    except AssertionError as exc:
        parts = [str(exc)]
        for log in sorted(where.glob("**/*.log")):
            tail = log.read_text(errors="replace").splitlines()[-lines:]
            parts.append(
                f"--- {log.relative_to(where)} (last {len(tail)} lines)\n" + "\n".join(tail)
            )
        for watch in sorted(where.glob("watch-*.jsonl")):
            events = [r for r in _rows(watch) if r["kind"] in ("event", "result")][-10:]
            parts.append(f"--- {watch.name}: last events\n" + "\n".join(map(json.dumps, events)))
        raise AssertionError("\n".join(parts)) from None


@contextlib.contextmanager
def _process(host: Host, argv: list[str], log: Path, env: dict[str, str]) -> Iterator[None]:
    proc = spawn(host.command(argv), env, log_file=log)
    try:
        yield
    finally:
        stop(proc, timeout=UP_STOP_TIMEOUT_S)


def test_lap_up_names_a_bad_peering_before_starting_anything(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    for var in ("LAP_CELL", "LAP_ZENOH_CONNECT"):
        monkeypatch.delenv(var, raising=False)
    for argv, said in (
        (["up", "--peer", "tcp/10.77.0.1"], "--peer: 'tcp/10.77.0.1' is not an endpoint"),
        (["up", "--listen", "10.77.0.1:7447"], "(no protocol)"),
        (["up", "--connect", "tcp/10.77.0.1:7447", "--peer", "tcp/10.77.0.2:7447"],
         "--connect starts no router"),
        (["up", "--no-router", "--peer", "tcp/10.77.0.2:7447"], "not with --no-router"),
        (["router", "--peer", "tcp/h:0"], "port '0' is not a TCP/UDP port"),
        (["router", "--name", "a/b"], "--name 'a/b': not a name"),
        (["up", "--secure", "--peer", "tcp/10.77.0.2:7447"], "--secure with --peer"),
        (["router", "--secure", "--peer", "tcp/10.77.0.2:7447"], "--secure with --peer"),
    ):  # fmt: skip
        assert main(argv) == 1, argv
        assert said in capsys.readouterr().err, argv


@pytest.mark.slow
def test_services_on_two_hosts_run_a_trial_and_survive_a_cut_link(tmp_path: Path) -> None:
    why = netns.unavailable()
    if why is not None:
        pytest.skip(why)
    t_start = time.monotonic()
    figures: dict[str, float] = {}
    with (
        netns.two_hosts() as (a, b, link),
        contextlib.ExitStack() as procs,
        _logs_on_failure(tmp_path),  # innermost: read while the services still run
    ):
        up = ["up", "--cell", CELL, "--port", str(PORT)]
        for host, only, extra, env in (
            (a, SERVICES_A, ["--router-name", "router-a"],
             _env(LAP_SIM_FAST="1", LAP_SIM_MAX_RATE=MAX_RATE)),
            (b, SERVICES_B, ["--router-name", "router-b", "--peer", a.endpoint(PORT)], _env()),
        ):  # fmt: skip
            work = tmp_path / host.name
            work.mkdir()
            env.update(LAP_DATA_DIR=str(work / "data"), LAP_RECORDINGS_DIR=str(work / "rec"))
            argv = lap_command(*up, "--listen", host.endpoint(PORT), *extra,
                               *[a for name in only for a in ("--only", name)])  # fmt: skip
            procs.enter_context(_process(host, argv, work / "lap-up.log", env))
        _wait(lambda: _everyone_ok(b), 300, f"lap status on host b lists {sorted(EVERYONE)}")
        _wait(lambda: _everyone_ok(a), 60, "lap status on host a lists everyone")
        figures["up_s"] = time.monotonic() - t_start

        # ---- a demo trial across the hosts (the operator on b, the robot on a)
        t_demo = time.monotonic()
        out = tmp_path / "demo"
        demo = _run(b, lap_command("demo", "--cell", CELL, "--trials", "1", "--splice",
                                   "smooth", "--out", str(out), "--wait", "60", "--json"),
                    timeout=900)  # fmt: skip
        assert demo.returncode == 0, demo.stderr[-3000:]
        trial = json.loads((out / "report.json").read_text())["trials"][0]
        before, after = trial["mse_mm2"]["L1_vs_D2"], trial["mse_mm2"]["L2_vs_D2"]
        assert after["segment"][1] < before["segment"][1] / 3, trial["mse_mm2"]
        assert trial["production"]["status"] == "completed", trial["production"]
        figures["demo_s"] = time.monotonic() - t_demo
        acked = _versions(b)
        assert len(acked) == 1 and len(next(iter(acked.values()))) >= 2, acked  # L1, L2
        skill = next(iter(acked))

        # ---- a run from b on the robot on a; the cable is pulled during it
        watch_a, watch_b = tmp_path / "watch-a.jsonl", tmp_path / "watch-b.jsonl"
        for host, path in ((a, watch_a), (b, watch_b)):
            argv = [sys.executable, "-m", "tests.hosts.agent", "watch", str(path)]
            procs.enter_context(_process(host, argv, tmp_path / f"{path.stem}.log", _env()))
            _wait(lambda p=path: any(r["kind"] == "ready" for r in _rows(p)), 60, f"{path}")
        run = _ask(b, keys.LEARNING_COMMAND, "LearningCommand",
                   {"command": "run", "skill": skill}, 60)  # fmt: skip
        assert run["ok"] and run["reply"]["state"] == "running", run

        def moving() -> dict[str, Any] | None:
            return next((r for r in _rows(watch_a) if r["kind"] == "state"
                         and r["execution_id"] and r["progress"] > 0.03), None)  # fmt: skip

        execution = _wait(moving, 60, "the robot on a runs the skill")["execution_id"]
        link.cut()
        t_cut = time.time()

        def stopped() -> dict[str, Any] | None:
            return next((r for r in _rows(watch_a) if r["kind"] == "result"
                         and r["execution_id"] == execution), None)  # fmt: skip

        result = _wait(stopped, 30, "robot-sim ends the run whose owner it lost")
        assert result["status"] == "stopped", result
        assert "owner 'learning' went away" in result["message"], result
        figures["robot_stopped_after_cut_s"] = result["wall"] - t_cut

        def dropped() -> dict[str, Any] | None:
            # its token gone (the 3 s lease), or its states (robot.silence.ROBOT_SILENCE_S, 5 s):
            # either way the run is dropped, nothing stored
            return next((r for r in _rows(watch_b) if r["kind"] == "event" and r["message"]
                         and ("robot-sim went away" in r["message"]
                              or "robot-sim sent no state" in r["message"])), None)  # fmt: skip

        ev = _wait(dropped, 30, "learning on b drops the run it cannot finish")
        assert ev["state"] == "idle", ev
        figures["learning_idle_after_cut_s"] = ev["wall"] - t_cut

        # ---- during the cut: what cannot cross fails clearly; what b can do is kept
        refused = _ask(b, keys.LEARNING_COMMAND, "LearningCommand",
                       {"command": "run", "skill": skill}, 30)  # fmt: skip
        assert not refused["ok"] and "robot" in refused["error"], refused
        stop_reply = _ask(b, keys.ROBOT_STOP, "StopRequest", {"reason": "cut"}, 5)
        assert not stop_reply["ok"] and stop_reply["code"] == "no_reply", stop_reply
        demo_d1 = m.TrajectoryMsg.from_trajectory(eight_demo(EightSpec(duration_s=4.0,
                                                                      rate_hz=100.0)))  # fmt: skip
        taught = _ask(b, keys.LEARNING_COMMAND, "LearningCommand",
                      {"command": "learn", "skill": "taught-in-the-cut",
                       "demonstration": demo_d1.model_dump(mode="json")}, 60)  # fmt: skip
        assert taught["ok"], taught
        acked["taught-in-the-cut"] = [1]
        assert _versions(b) == acked
        cut_states = [r for r in _rows(watch_a) if r["kind"] == "state"
                      and r["wall"] > result["wall"] + 0.5]  # fmt: skip
        assert cut_states and all(not r["execution_id"] for r in cut_states), cut_states[-3:]

        # ---- the cable goes back in
        link.restore()
        t_restore, t_restore_wall = time.monotonic(), time.time()

        def state_on_b() -> dict[str, Any] | None:
            return next((r for r in _rows(watch_b) if r["kind"] == "state"
                         and r["wall"] > t_restore_wall), None)  # fmt: skip

        first = _wait(state_on_b, 60, "robot state reaches host b again")
        figures["state_on_b_after_restore_s"] = first["wall"] - t_restore_wall
        _wait(lambda: _everyone_ok(b), 60, "after the restore, host b sees everyone again")
        figures["b_sees_everyone_after_restore_s"] = time.monotonic() - t_restore
        _wait(lambda: _everyone_ok(a), 60, "after the restore, host a sees everyone again")
        figures["a_sees_everyone_after_restore_s"] = time.monotonic() - t_restore
        t_back = time.time()

        # the robot does not resume by itself: 3 s of its state after both sides are back
        def observed() -> bool:
            return any(r["kind"] == "state" and r["wall"] > t_back + 3.0 for r in _rows(watch_a))

        _wait(observed, 30, "3 s of robot state after the restore")
        rest = result["wall"] + 0.5  # a stop holds within 0.1 s
        held = [r for r in _rows(watch_a) if r["kind"] == "state" and r["wall"] > rest]
        assert all(not r["execution_id"] for r in held), held[-3:]
        spread = max(max(r["ee"][i] for r in held) - min(r["ee"][i] for r in held)
                     for i in range(3))  # fmt: skip
        assert spread < 1e-3, f"the robot moved {spread * 1e3:.2f} mm while held"
        # nothing acknowledged is lost: every version learning replied to is in its store
        assert _versions(b) == acked
        # and the command path across the hosts works again: a run from b moves the robot
        again = _ask(b, keys.LEARNING_COMMAND, "LearningCommand",
                     {"command": "run", "skill": skill}, 60)  # fmt: skip
        assert again["ok"], again
        t_again = time.time()
        _wait(lambda: any(r["kind"] == "state" and r["wall"] > t_again and r["execution_id"]
                          for r in _rows(watch_a)), 30, "the robot on a runs again")  # fmt: skip
        halted = _ask(b, keys.LEARNING_COMMAND, "LearningCommand",
                      {"command": "abort"}, 30)  # fmt: skip
        assert halted["ok"] and halted["reply"]["state"] == "idle", halted
    # the test's namespaces are gone with it
    listed = subprocess.run([netns.IP, "netns", "list"], capture_output=True, text=True,
                            check=False).stdout  # fmt: skip
    assert a.netns not in listed and b.netns not in listed, listed
    figures["total_s"] = time.monotonic() - t_start
    print("multi-host figures:", json.dumps({k: round(v, 2) for k, v in figures.items()}))
