"""Messages: every model round-trips (in memory and through a real router), bad input is named."""

from __future__ import annotations

import json
import threading
import time

import numpy as np
import pytest
import zenoh
from pydantic import BaseModel, ValidationError

from lap_common.bus import keys
from lap_common.bus import messages as m
from lap_common.core.trajectory import Trajectory
from tests.bus.examples import examples, trajectory


def test_every_model_has_an_example() -> None:
    assert set(examples()) == set(m.MODELS)


@pytest.mark.parametrize("model", m.MODELS, ids=lambda c: c.__name__)
def test_round_trip_in_memory(model: type[BaseModel]) -> None:
    msg = examples()[model]
    back = m.decode(model, m.encode(msg))
    assert back == msg
    assert m.encode(back) == m.encode(msg)


def test_round_trip_through_the_router(session: zenoh.Session, router: object) -> None:
    """Every message published through the router arrives intact, with its schema encoding.

    The publisher is a plain Zenoh client (no namespace, as a client in another language
    would be): it writes whole keys, ``lap/default/...``; LAP's session reads them relative
    to its cell."""
    got: dict[str, tuple[bytes, str]] = {}
    done = threading.Event()
    exs = examples()

    def on_sample(sample: zenoh.Sample) -> None:
        got[keys.last_chunk(str(sample.key_expr))] = (
            sample.payload.to_bytes(),
            str(sample.encoding),
        )
        if len(got) == len(exs):
            done.set()

    sub = session.declare_subscriber("test/roundtrip/*", on_sample)
    other = zenoh.open(zenoh.Config.from_json5(session_cfg(router)))
    try:
        time.sleep(0.2)
        for model, msg in exs.items():
            # reliable (the default drops under congestion: a loaded machine lost some)
            other.put(keys.in_cell(f"test/roundtrip/{model.__name__}", "default"), m.encode(msg),
                      encoding=m.encoding_of(model),
                      congestion_control=zenoh.CongestionControl.BLOCK)  # fmt: skip
        assert done.wait(30.0), f"missing {set(c.__name__ for c in exs) - set(got)}"
    finally:
        sub.undeclare()
        other.close()
    for model, msg in exs.items():
        data, enc = got[model.__name__]
        assert m.decode(model, data) == msg
        assert enc == f"application/json;{m.schema_id(model)}"


def session_cfg(router: object) -> str:
    ep = router.endpoint  # type: ignore[attr-defined]
    return json.dumps(
        {
            "mode": "client",
            "connect": {"endpoints": [ep]},
            "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        }
    )


def test_trajectory_converts_to_and_from_core() -> None:
    traj = trajectory(500)
    msg = m.TrajectoryMsg.from_trajectory(traj)
    back = m.TrajectoryMsg.model_validate_json(msg.model_dump_json()).trajectory
    assert isinstance(back, Trajectory)
    np.testing.assert_array_equal(back.t, traj.t)
    np.testing.assert_array_equal(back.y, traj.y)
    assert back.impedance is not None
    assert traj.impedance is not None
    np.testing.assert_array_equal(back.impedance, traj.impedance)
    no_imp = m.TrajectoryMsg.from_trajectory(trajectory(50, impedance=False))
    assert (
        m.TrajectoryMsg.model_validate_json(no_imp.model_dump_json()).trajectory.impedance is None
    )


def test_large_trajectory_is_compact_and_fast() -> None:
    t = np.arange(60_000) / 1000.0
    traj = Trajectory(t, np.stack([t, t, t], axis=1))
    t0 = time.perf_counter()
    data = m.encode(
        m.ExecuteRequest(
            execution_id="big", trajectory=m.TrajectoryMsg.from_trajectory(traj), owner="test"
        )
    )
    back = m.ExecuteRequest.from_bytes(data).trajectory.trajectory
    elapsed = time.perf_counter() - t0
    assert len(data) < 60_000 * 4 * 8 * 1.4  # base64 of the raw doubles, not JSON floats
    np.testing.assert_array_equal(back.y, traj.y)
    assert elapsed < 0.5  # generous: CI machines vary; the bench measures the real figure


def _err(model: type[BaseModel], payload: bytes | str) -> tuple[str, str | None]:
    with pytest.raises(ValidationError) as info:
        model.model_validate_json(payload)
    return m.describe_error(info.value)


def _with(msg: BaseModel, **changes: object) -> str:
    d = json.loads(m.encode(msg))
    d.update(changes)
    return json.dumps(d)


def test_bad_input_names_the_problem() -> None:
    ex = examples()
    state = ex[m.RobotState]
    text, field = _err(m.RobotState, _with(state, schema_version=2))
    assert field == "schema_version"
    assert "got 2" in text
    text, field = _err(m.RobotState, _with(state, colour="red"))
    assert field == "colour"
    assert "Extra inputs" in text
    text, field = _err(m.RobotState, _with(state, q=[0.0] * 6))
    assert field is not None
    assert field.startswith("q")
    # NaN in a small field (JSON has no NaN: Python's json writes it, pydantic refuses it)
    text, field = _err(m.RobotState, _with(state, stamp_s=float("nan")))
    assert field == "stamp_s"
    text, field = _err(m.RobotState, b"\xff\xfe not json")
    assert "JSON" in text
    text, field = _err(m.LearningCommand, b'{"command": "fly"}')
    assert "fly" in text or "command" in text


def test_bad_arrays_are_rejected() -> None:
    good = m.Float64Array.encode(np.ones((20, 3)))
    d = json.loads(good.model_dump_json())
    with pytest.raises(ValidationError, match="base64"):
        m.Float64Array.model_validate({**d, "data": "!!!not base64!!!"})
    with pytest.raises(ValidationError, match="bytes"):
        m.Float64Array.model_validate({**d, "shape": [21, 3]})
    with pytest.raises(ValidationError, match="dtype"):
        m.Float64Array.model_validate({**d, "dtype": "<f4"})
    bad = np.ones((20, 3))
    bad[4, 2] = np.nan
    raw = m.Float64Array.model_construct(
        dtype="<f8", shape=(20, 3), data=m.pybase64.b64encode(bad.tobytes()).decode()
    )
    with pytest.raises(ValidationError, match=r"element \[4, 2\].*not a finite number"):
        m.Float64Array.model_validate(raw.model_dump())
    with pytest.raises(ValueError, match="finite"):
        m.Float64Array.encode(bad)


def test_bad_trajectory_is_rejected_with_the_row() -> None:
    t = np.arange(30) / 100.0
    t[10] = t[9]
    tm = {
        "t": m.Float64Array.encode(t).model_dump(),
        "y": m.Float64Array.encode(np.zeros((30, 3))).model_dump(),
    }
    with pytest.raises(ValidationError, match="does not increase"):
        m.TrajectoryMsg.model_validate(tm)
    tm["t"] = m.Float64Array.encode(np.arange(5) / 10).model_dump()
    with pytest.raises(ValidationError, match="shape"):
        m.TrajectoryMsg.model_validate(tm)


def test_a_trajectory_beyond_the_limits_is_refused_from_its_shape() -> None:
    # the data does not fit the shape: only a check of the shape before decoding the data
    # (which would otherwise cost ~5x the message's size in memory) gives these errors
    t = m.Float64Array.encode(np.arange(30) / 100.0).model_dump()
    y = m.Float64Array.encode(np.zeros((30, 3))).model_dump()
    many = {"dtype": "<f8", "shape": [m.MAX_SAMPLES + 1], "data": ""}
    with pytest.raises(ValidationError, match=f"{m.MAX_SAMPLES + 1} samples; at most") as e:
        m.TrajectoryMsg.model_validate_json(json.dumps({"t": many, "y": y}))
    assert "bytes" not in str(e.value)
    wide = {"dtype": "<f8", "shape": [30, m.MAX_DIMS + 1], "data": ""}
    with pytest.raises(ValidationError, match=f"{m.MAX_DIMS + 1} position columns; at most"):
        m.TrajectoryMsg.model_validate_json(json.dumps({"t": t, "y": wide}))
    flags = {"dtype": "|u1", "shape": [m.MAX_SAMPLES + 1], "data": ""}
    with pytest.raises(ValidationError, match="samples; at most"):
        m.TrajectoryMsg.model_validate_json(json.dumps({"t": t, "y": y, "impedance": flags}))
    # the same 10^6 samples declared in another shape (review): refused from the shape too
    for name, shape in (("t", [1, m.MAX_SAMPLES + 1]), ("y", [1, 3, m.MAX_SAMPLES + 1]),
                        ("y", [3, 1, m.MAX_SAMPLES + 1])):  # fmt: skip
        odd = {"t": t, "y": y, name: {"dtype": "<f8", "shape": shape, "data": ""}}
        with pytest.raises(ValidationError, match=r"dimension\(s\)") as e:
            m.TrajectoryMsg.model_validate_json(json.dumps(odd))
        assert "bytes" not in str(e.value)
    quat = {"dtype": "<f8", "shape": [30, 3], "data": ""}
    with pytest.raises(ValidationError, match=r"must have 4 columns \(qx, qy, qz, qw\)"):
        m.TrajectoryMsg.model_validate_json(json.dumps({"t": t, "y": y, "orientation": quat}))
    # data that does not fit its shape is refused from its length, before it is decoded
    with pytest.raises(ValidationError, match="data has 3 bytes; shape \\[30\\] of <f8 needs 240"):
        m.TrajectoryMsg.model_validate_json(json.dumps({"t": {**t, "data": "AAAA"}, "y": y}))
    # the schemas say the limits in words
    for kind in (m.SampleFloat64Array, m.PositionArray, m.OrientationArray, m.SampleBoolArray):
        assert f"at most {m.MAX_SAMPLES} rows" in " ".join((kind.__doc__ or "").split())
    assert f"{m.MAX_DIMS} columns" in " ".join((m.PositionArray.__doc__ or "").split())
    # within the limits, and built in Python from a core trajectory, it still round-trips
    ok = m.TrajectoryMsg.model_validate_json(json.dumps({"t": t, "y": y}))
    again = m.TrajectoryMsg.from_trajectory(ok.trajectory).model_dump_json()
    assert m.TrajectoryMsg.model_validate_json(again, strict=True) == ok


def test_models_are_frozen() -> None:
    msg = examples()[m.StopRequest]
    with pytest.raises(ValidationError):
        msg.reason = "changed"  # type: ignore[misc]


def test_key_table_names_real_messages() -> None:
    for spec in keys.KEYS:
        for name in (spec.message, spec.reply):
            if name not in (None, "-"):
                assert name in m.BY_NAME, f"{spec.key}: no message {name}"
    assert keys.spec_for("audio/mic") is keys.spec_for("lap/a/audio/mic") is not None
    assert keys.spec_for("lap/a/audio/mic").key == "audio/<source>"  # type: ignore[union-attr]
    assert keys.qos_for(keys.ROBOT_STATE) is keys.TELEMETRY
    with pytest.raises(ValueError, match="not a valid name"):
        keys.robot_execution("a/b")
    with pytest.raises(ValueError, match="not a valid name"):
        keys.alive("*")


@pytest.mark.parametrize("bad", ["", "a/b", "*", "**", "$x", "a?", "a#", "-a", "x" * 65])
def test_cell_names_are_key_chunks(bad: str) -> None:
    """A cell becomes the key chunk lap/<cell>/: anything else is refused, saying why."""
    with pytest.raises(keys.CellError, match="not a valid cell name"):
        keys.check_cell(bad)
    with pytest.raises(keys.CellError):
        keys.current_cell({"LAP_CELL": bad} if bad else {"LAP_CELL": "a b"})


def test_cell_keys() -> None:
    assert keys.current_cell({}) == keys.DEFAULT_CELL == "default"
    assert keys.current_cell({"LAP_CELL": "cell-a"}) == "cell-a"
    assert keys.namespace("a") == "lap/a"
    assert keys.in_cell(keys.ROBOT_STATE, "a") == "lap/a/robot/state"
    assert keys.in_cell(keys.STATUS_ALL, "*") == "lap/*/status/*"
    assert keys.split_cell("lap/a/status/x") == ("a", "status/x")
    assert keys.split_cell("robot/state") is None
    assert all(s.full == f"lap/<cell>/{s.key}" for s in keys.KEYS if s.space == "cell")
    assert all(s.full == f"lap/library/{s.key}" for s in keys.KEYS if s.space == "library")


@pytest.mark.parametrize("doc", ["docs/backbone.md", "README.md"])
def test_docs_list_every_key(doc: str) -> None:
    from pathlib import Path

    text = (Path(__file__).resolve().parents[2] / doc).read_text()
    # the whole table, row by row as keys.KEYS gives it (QoS in the backbone's)
    for row in keys.markdown_table(qos=doc != "README.md").split("\n"):
        assert row in text, f"{doc}: not as keys.KEYS has it: {row}"


def test_a_payload_with_100000_problems_is_named_by_its_first() -> None:
    """A megabyte of unknown fields is 100,000 problems: the first is named, and the
    count, the same as for a few (read from pydantic's JSON rendering past 64)."""
    state = json.loads(m.encode(examples()[m.LearningEvent]))
    few = dict(state, **{f"x{i}": 0 for i in range(3)})
    many = dict(state, **{f"x{i}": 0 for i in range(100_000)})
    assert _err(m.LearningEvent, json.dumps(few)) == ("x0: Extra inputs are not permitted "
                                                       "(and 2 more)", "x0")  # fmt: skip
    assert _err(m.LearningEvent, json.dumps(many)) == ("x0: Extra inputs are not permitted "
                                                        "(and 99999 more)", "x0")  # fmt: skip
    # a wrong literal past the threshold is still named, without its value
    bad = dict(many, kind="flying")
    text, field = _err(m.LearningEvent, json.dumps(bad))
    assert field == "kind" and "(and 100000 more)" in text
