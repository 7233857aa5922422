"""One valid instance of every message model (the tests check that none is missing)."""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel

from lap_common.bus import messages as m
from lap_common.core.trajectory import Trajectory


def trajectory(n: int = 200, impedance: bool = True) -> Trajectory:
    t = np.arange(n) / 1000.0
    y = np.stack([0.5 + 0.1 * np.sin(t), 0.1 * np.cos(t), 0.2 + t], axis=1)
    imp = (np.arange(n) % 7 == 0) if impedance else None
    return Trajectory(t, y, imp)


def examples() -> dict[type[BaseModel], BaseModel]:
    tm = m.TrajectoryMsg.from_trajectory(trajectory())
    version = m.VersionInfo(
        version=2,
        created_s=1.7e9,
        parent=1,
        demonstration="d0002",
        splice=m.Splice.SMOOTH,
        segment=(8.0, 12.0),
        window=(7.96, 12.04),
        duration_s=20.0,
        metrics=m.VersionMetrics(
            mse_before_full_mm2=(537.9, 605.0, 0.1),
            mse_after_full_mm2=(4.0, 3.0, 0.1),
            outside_rms_mm=0.01,
            compute_ms=30.0,
        ),
    )
    skill = m.SkillInfo(
        skill="eight", version=2, duration_s=20.0, created_s=1.7e9, versions=(version,)
    )
    l1 = m.VersionInfo(version=1, created_s=1.7e9, demonstration="d0001", duration_s=20.0,
                       cell="a", session="s1", software="0.1.0")  # fmt: skip
    l2 = version.model_copy(update={"accepted": True, "accepted_s": 1.7e9 + 60, "cell": "a"})
    provenance = m.SkillProvenance(
        source_cell="a", skill="eight", version=2, session="s1", host="cell-a",
        software="0.1.0", taught_s=1.7e9, corrected_s=(1.7e9,), accepted_s=1.7e9 + 60,
        published_s=1.7e9 + 90, lineage=(l1, l2), demonstrations=2, archive_bytes=22,
        content_sha256="0" * 64,
    )  # fmt: skip
    joints = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7)
    out: list[BaseModel] = [
        m.RobotState(
            seq=3,
            stamp_s=1.7e9,
            mode=m.RobotMode.IMPEDANCE,
            q=joints,
            dq=joints,
            tau=joints,
            ee_position=(0.5, 0.0, 0.2),
            ee_orientation=(1.0, 0.0, 0.0, 0.0),
            ee_velocity=(0.0, 0.01, 0.0),
            external_force=(1.0, 2.0, 3.0),
            execution_id="run-1",
            progress=0.25,
        ),
        m.ModeRequest(
            mode=m.RobotMode.IMPEDANCE,
            stiffness=m.Stiffness(translational=(300.0, 300.0, 300.0), rotational=(30.0,) * 3),
            speed_scale=0.5,
        ),
        m.ModeReply(mode=m.RobotMode.IMPEDANCE, previous=m.RobotMode.POSITION),
        m.ExecuteRequest(execution_id="run-1", trajectory=tm, speed_scale=0.8, owner="learning"),
        m.ExecuteReply(
            execution_id="run-1", result_key="lap/robot/execution/run-1", expected_duration_s=0.2
        ),
        m.ExecutionResult(execution_id="run-1", status="completed", executed=tm),
        m.StopRequest(reason="operator said stop"),
        m.StopReply(stopped=True, execution_id="run-1"),
        m.RecordRequest(action="start"),
        m.OperatorScript(script_id="teach-1", kind="teach", path=tm, seed=3),
        m.OperatorScriptReply(script_id="teach-1", starts_at_s=12.5, ends_at_s=33.0),
        m.RecordReply(recording=tm, samples=200),
        m.OperatorWrench(seq=1, stamp_s=1.7e9, force=(0.0, -5.0, 0.0)),
        m.AudioChunk(
            source="mic",
            seq=0,
            stamp_s=1.7e9,
            sample_rate_hz=16000,
            channels=2,
            pcm=m.Int16Array.encode(np.arange(-100, 100, dtype=np.int16)),
        ),
        m.SpeechCommand(
            command=m.VoiceCommand.IMPEDANCE,
            phrase="보정 모드",
            confidence=0.9,
            language="ko",
            t_start_s=1.0,
            t_end_s=1.8,
            source="mic",
            stamp_s=1.7e9,
        ),
        m.Feedback(
            kind="refused",
            command="position",
            text="position: not possible while idle (only when correcting)",
            stamp_s=1.7e9,
            sample_rate_hz=16000,
            pcm=m.Int16Array.encode(np.arange(-50, 50, dtype=np.int16)),
        ),
        m.LearnRequest(skill="eight", demonstration=tm, n_kernels=100),
        m.AdaptRequest(skill="eight", correction=tm, splice=m.Splice.HARD, region=(0.05, 0.1)),
        m.GetSkillRequest(skill="eight", version=1),
        m.ListSkillsRequest(),
        m.LearningCommand(m.AdaptRequest(skill="eight", correction=tm)),
        m.LearningReply(
            skills=(skill,),
            trajectory=tm,
            mse=(m.MsePerAxis(label="L2 vs D2", axes=("x", "y"), mse_m2=(4.4e-4, 2.7e-4)),),
        ),
        m.RecordCommand(skill="eight", n_kernels=100),
        m.RunRequest(skill="eight", correction_speed=0.4),
        m.ActionRequest(command="accept", skill="eight"),
        m.ConfigureRequest(skill="eight", splice=m.Splice.HARD),
        m.DeleteSkillRequest(skill="eight"),
        m.ExportSkillRequest(skill="eight"),
        m.ImportSkillRequest(archive="UEsFBgAAAAAAAAAAAAAAAAAAAAAAAA==", skill="eight2"),
        m.PublishSkillRequest(skill="eight"),
        m.FetchSkillRequest(skill="eight", source_cell="a", name="eight-a"),
        m.LibraryPublishRequest(provenance=provenance, archive="UEsFBgAAAAAAAAAAAAAAAAAAAAAAAA=="),
        m.LibraryFetchRequest(release=1),
        m.LibraryListRequest(source_cell="a"),
        m.LibraryReply(
            releases=(provenance.model_copy(update={"release": 1}),),
            message="published a/eight release 1",
        ),
        m.LearningEvent(
            skill=skill,
            kind="adapted",
            state="finishing",
            version=version,
            message="L2 from D2 d0002",
            command="position",
            stamp_s=1.7e9,
        ),
        m.ProductionCommand(skill="eight", version=2, cycles=3, speed=2.0),
        m.ProductionReply(
            run_id="prod-eight-1",
            state="running",
            execution_id="prod-eight-1-c1",
            skill="eight",
            version=2,
            cycles=3,
            duration_s=8.0,
            speedup=2.5,
            max_speedup=4.9,
            binding="A4 velocity",
            peak_velocity_ratio=0.8,
            peak_acceleration_ratio=0.5,
            within_limits=True,
            running=True,
        ),
        m.ProductionEvent(
            run_id="prod-eight-1",
            kind="cycle",
            state="running",
            skill="eight",
            version=2,
            cycles=3,
            cycles_done=1,
            cycle_time_s=8.0,
            speedup=2.5,
            max_speedup=4.9,
            scaling="optimal",
            binding="A4 velocity",
            within_limits=True,
            cycle=1,
            execution_id="prod-eight-1-c1",
            status="completed",
            tracking_rms_mm=0.4,
            tracking_max_mm=0.9,
            stamp_s=1.7e9,
        ),
        m.ErrorReply(
            code=m.ErrorCode.INVALID_PAYLOAD, message="x: bad", field="x", key="lap/robot/mode"
        ),
        m.StatusRequest(),
        m.StatusInfo(
            name="robot-sim",
            version="0.1.0",
            pid=12,
            host="h",
            started_s=1.7e9,
            uptime_s=3.0,
            session="s",
            counters={"received": 3},
        ),
    ]
    return {type(x): x for x in out}
