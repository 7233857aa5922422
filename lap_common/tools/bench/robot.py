"""``lap bench robot``: the simulated robot's figures (JSON under ``"robot"``).

rtf_unpaced
    simulated seconds per wall second of the running service (controller, 1 kHz
    physics, 250 Hz state publishing through a real router to a client that decodes
    every state) while it executes a 120 s eight as fast as possible: the median of
    three runs (one with ``--quick``), each listed in ``rtf_unpaced_runs``.
tracking_rms_mm
    TCP against the reference on the paper's eight (20 s) in position mode.
pen_contact_fraction
    samples of that run with the marker drawing on the plate.
orientation_rms_deg
    the tool's orientation against the reference's on the full-pose eight (20 s, the pen
    tilted 20° on the lower loop and yawed ±15°: ``eight_demo(tilt=TiltSpec())``) in
    position mode, degrees (``orientation_max_deg`` its largest; ``pose_tracking_rms_mm``
    the position on the same run).
rotational_reach_deg
    how far a torque of :data:`REACH_TORQUE_NM` turns the tool in impedance mode at the
    default rotational stiffness (a hold in the air, after 1.5 s), degrees;
    ``rotational_reach_expected_deg`` is torque / stiffness.
operator_reach_fraction
    median fraction of the way from the reference to its target that the
    simulated operator (at most 40 N) gets the TCP in impedance mode, over a
    correction of the eight's lower loop.
mode_switch_jump_mm
    largest TCP displacement within 0.3 s of a switch between the modes, at
    a hold with the marker on the plate (position ↔ impedance) and in the air
    (free-drive).
check_ms_20s
    median wall time of the robot layer's trajectory check (``check_path``: workspace,
    approach, the joint path at every sample, ranges, speeds) of the 20 s eight at
    500 Hz (10 001 samples), in process, ms.
"""

from __future__ import annotations

import sys
import tempfile
import time
from typing import Any

import numpy as np
import zenoh

from lap_common.bus import keys
from lap_common.bus import messages as m
from lap_common.bus.runtime import request
from lap_common.bus.zenoh_config import client_config
from lap_common.core.examples import (
    CorrectionSpec,
    EightSpec,
    TiltSpec,
    eight_correction,
    eight_demo,
)
from lap_common.core.rotation import geodesic_deg, matrix_to_quat
from lap_common.robot.checks import check_path
from lap_common.robot.iiwa14 import HOME_POSTURE
from lap_common.robot.kinematics import inverse_kinematics
from lap_common.tools.supervisor import clean_env, router_process, spawn, stop, wait_for_token
from services.robot_sim.scenarios import correct
from services.robot_sim.sim import Mode, Simulator

EIGHT = EightSpec(duration_s=20.0)
#: rotational_reach_deg: the torque the hand twists the tool with, N·m (about x)
REACH_TORQUE_NM = 2.0


def tracking_and_contact() -> dict[str, float]:
    sim = Simulator()
    demo = eight_demo(EIGHT)
    ref = sim.execute(demo.t, demo.y, "bench")
    err, drawing = [], []
    while not sim.finished:
        sim.step(2)
        if ref.s > ref.approach_s:
            err.append(float(np.linalg.norm(sim.tcp_position() - sim.reference_point()[0])))
            drawing.append(sim.pen_drawing())
    return {
        "tracking_rms_mm": float(np.sqrt(np.mean(np.square(err)))) * 1000.0,
        "tracking_max_mm": float(np.max(err)) * 1000.0,
        "pen_contact_fraction": float(np.mean(drawing)),
    }


def pose_tracking() -> dict[str, float]:
    """Position mode on the full-pose eight: orientation (degrees) and position errors."""
    sim = Simulator()
    demo = eight_demo(EIGHT, tilt=TiltSpec())
    ref = sim.execute(demo.t, demo.y, "bench-pose", orientation=demo.orientation)
    rot, pos = [], []
    while not sim.finished:
        sim.step(2)
        if ref.s > ref.approach_s:
            x, _, R, _ = sim.reference_pose()
            q = sim.tcp_quaternion()[None]
            rot.append(float(geodesic_deg(q, matrix_to_quat(R)[None])[0]))
            pos.append(float(np.linalg.norm(sim.tcp_position() - x)))
    return {
        "orientation_rms_deg": float(np.sqrt(np.mean(np.square(rot)))),
        "orientation_max_deg": float(np.max(rot)),
        "pose_tracking_rms_mm": float(np.sqrt(np.mean(np.square(pos)))) * 1000.0,
    }


def rotational_reach() -> dict[str, float]:
    """How far :data:`REACH_TORQUE_NM` about x turns the tool in impedance mode, degrees."""
    sim = Simulator(start_tcp=np.array([0.55, 0.0, 0.16]))
    sim.set_mode(Mode.IMPEDANCE)
    sim.step(300)
    q0 = sim.tcp_quaternion()[None]
    torque = np.array([REACH_TORQUE_NM, 0.0, 0.0])
    sim.wrench_sources.append(lambda *_: (np.zeros(3), torque))
    sim.step(1500)
    turned = float(geodesic_deg(sim.tcp_quaternion()[None], q0)[0])
    return {
        "rotational_reach_deg": turned,
        "rotational_reach_expected_deg": float(
            np.degrees(REACH_TORQUE_NM / sim.control.rot_stiffness_nm_rad)
        ),
    }


def operator_reach() -> float:
    sim = Simulator()
    demo = eight_demo(EIGHT)
    _, intended = eight_correction(EIGHT, CorrectionSpec())

    def wanted(s: float) -> np.ndarray:
        return np.array([np.interp(s, intended.t, intended.y[:, j]) for j in range(3)])

    run = correct(sim, demo.t, demo.y, wanted, (10.4, 16.4))
    return float(np.median(run.reach))


def switch_jump() -> float:
    worst = 0.0
    for height, modes in (
        (0.10, [Mode.IMPEDANCE, Mode.POSITION]),
        (0.15, [Mode.IMPEDANCE, Mode.FREEDRIVE, Mode.POSITION]),
    ):
        sim = Simulator(start_tcp=np.array([0.55, 0.0, height]))
        sim.step(500)
        for mode in modes:
            x0 = sim.tcp_position()
            sim.set_mode(mode)
            for _ in range(300):
                sim.step(1)
                worst = max(worst, float(np.linalg.norm(sim.tcp_position() - x0)))
    return worst * 1000.0


def check_ms_20s(repeats: int = 7) -> float:
    """Median wall time of ``check_path`` on the 20 s eight at 500 Hz, ms (after a warm-up)."""
    demo = eight_demo(EightSpec(duration_s=20.0, rate_hz=500.0))
    seed = inverse_kinematics(np.array([0.55, 0.0, 0.132]), HOME_POSTURE)  # robot-sim's start
    check_path(demo.t, demo.y, 1.0, seed)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        check_path(demo.t, demo.y, 1.0, seed)
        times.append(time.perf_counter() - t0)
    return float(np.median(times)) * 1000.0


def rtf_unpaced() -> dict[str, float]:
    """robot-sim as its own process (``--fast``) on a router; the figure from its state stream."""
    env = clean_env()
    # 120 s of robot time (some seconds of wall time: long enough to average over the
    # machine's hiccups, which a one-second run does not)
    demo = eight_demo(EightSpec(duration_s=120.0, rate_hz=200.0))
    with router_process(env=env) as router:
        child_env = {
            "LAP_ZENOH_CONNECT": router.endpoint,
            "LAP_SESSION": "bench-robot",
            "LAP_RECORDINGS_DIR": tempfile.mkdtemp(prefix="lap-bench-robot-"),
        }
        proc = spawn([sys.executable, "-m", "services.robot_sim", "--fast"], child_env)
        try:
            wait_for_token(router.endpoint, keys.alive("robot-sim"), timeout=60.0, proc=proc)
            with zenoh.open(client_config([router.endpoint], env={})) as client:
                # the motion's owner ("bench") holds its token, as robot-sim requires
                token = client.liveliness().declare_token(keys.alive("bench"))
                states: list[tuple[float, float]] = []
                done: list[float] = []
                sub = client.declare_subscriber(
                    keys.ROBOT_STATE,
                    lambda s: states.append(
                        (time.monotonic(), m.decode(m.RobotState, s.payload.to_bytes()).sim_time_s)
                    ),
                )
                res = client.declare_subscriber(
                    keys.robot_execution("rtf"), lambda s: done.append(time.monotonic())
                )
                req = m.ExecuteRequest(
                    execution_id="rtf",
                    trajectory=m.TrajectoryMsg.from_trajectory(demo),
                    owner="bench",
                )
                request(client, keys.ROBOT_EXECUTE, req, m.ExecuteReply, timeout=60)
                t0 = time.monotonic()
                while not done and time.monotonic() - t0 < 300:
                    time.sleep(0.01)
                res.undeclare()  # type: ignore[no-untyped-call]
                sub.undeclare()  # type: ignore[no-untyped-call]
                token.undeclare()  # type: ignore[no-untyped-call]
        finally:
            stop(proc)
    run = [s for s in states if t0 <= s[0] <= (done[0] if done else np.inf)]
    (w0, s0), (w1, s1) = run[0], run[-1]
    return {"rtf_unpaced": (s1 - s0) / (w1 - w0), "states_received": float(len(run))}


#: rtf_unpaced is the median of this many runs, each a fresh robot-sim process (a run's
#: speed depends on where the scheduler puts the loop beside the router's threads: on
#: this 2-core machine one run in three or four is 20-25 % slower throughout)
RTF_RUNS = 3


def run(quick: bool = False) -> dict[str, Any]:
    t0 = time.perf_counter()
    out: dict[str, Any] = {}
    runs = [rtf_unpaced() for _ in range(1 if quick else RTF_RUNS)]
    rates = sorted(r["rtf_unpaced"] for r in runs)
    out["rtf_unpaced"] = float(np.median(rates))
    out["rtf_unpaced_runs"] = rates
    out["states_received"] = float(np.median([r["states_received"] for r in runs]))
    out.update(tracking_and_contact())
    out.update(pose_tracking())
    out["operator_reach_fraction"] = operator_reach()
    out.update(rotational_reach())
    out["mode_switch_jump_mm"] = switch_jump()
    out["check_ms_20s"] = check_ms_20s()
    out["goals"] = {
        "rtf_unpaced": ">= 20",
        "tracking_rms_mm": "<= 0.5",
        "pen_contact_fraction": ">= 0.99",
        "orientation_rms_deg": "<= 0.1",
        "rotational_reach_deg": "τ/K ± 10%",
        "operator_reach_fraction": ">= 0.9",
        "mode_switch_jump_mm": "<= 1",
        "check_ms_20s": "<= 100",
    }
    out["wall_s"] = time.perf_counter() - t0
    return {"robot": out}


def format_table(result: dict[str, Any]) -> str:
    r = result["robot"]
    rows = [
        (
            "rtf_unpaced",
            f"{r['rtf_unpaced']:.1f}",
            f"eight 120 s, service + router, as fast as possible; median of "
            f"{', '.join(f'{x:.1f}' for x in r['rtf_unpaced_runs'])}",
        ),
        ("tracking_rms_mm", f"{r['tracking_rms_mm']:.3f}", f"max {r['tracking_max_mm']:.3f} mm"),
        ("pen_contact_fraction", f"{r['pen_contact_fraction']:.4f}", "marker drawing on the plate"),
        (
            "orientation_rms_deg",
            f"{r['orientation_rms_deg']:.4f}",
            f"tilted eight 20 s; max {r['orientation_max_deg']:.3f}°, position "
            f"{r['pose_tracking_rms_mm']:.3f} mm RMS",
        ),
        (
            "rotational_reach_deg",
            f"{r['rotational_reach_deg']:.2f}",
            f"impedance, {REACH_TORQUE_NM:g} N·m; torque / stiffness "
            f"{r['rotational_reach_expected_deg']:.2f}°",
        ),
        (
            "operator_reach_fraction",
            f"{r['operator_reach_fraction']:.3f}",
            "impedance mode, <= 40 N",
        ),
        ("mode_switch_jump_mm", f"{r['mode_switch_jump_mm']:.3f}", "within 0.3 s of a switch"),
        ("check_ms_20s", f"{r['check_ms_20s']:.1f}", "check_path, eight 20 s at 500 Hz"),
    ]
    lines = ["robot-sim (MuJoCo iiwa 14, 1 kHz)", f"{'figure':26}{'value':>10}  {'goal':8}  note"]
    for name, value, note in rows:
        lines.append(f"{name:26}{value:>10}  {r['goals'][name]:8}  {note}")
    lines.append(f"wall time {r['wall_s']:.0f} s")
    return "\n".join(lines)
