"""The running speech service over Zenoh: commands from audio streams, no command from other
speech, bad chunks rejected and counted while it keeps serving, the Rerun log, ``lap mic``."""

from __future__ import annotations

import contextlib
import json
import queue
import subprocess
import sys
import time
from collections.abc import Iterator

import numpy as np
import pytest
import zenoh

from lap_common.bus import keys, recording
from lap_common.bus import messages as m
from lap_common.bus.runtime import request
from lap_common.bus.zenoh_config import client_config
from lap_common.tools.speech import synth
from lap_common.tools.supervisor import lap_command
from services.speech.audio import write_wav
from services.speech.mic import AudioPublisher, stream_pcm


@pytest.fixture
def bus(speech_service) -> Iterator[tuple[zenoh.Session, queue.SimpleQueue[m.SpeechCommand]]]:  # type: ignore[no-untyped-def]
    session = zenoh.open(client_config([speech_service.router.endpoint], env={}))
    got: queue.SimpleQueue[m.SpeechCommand] = queue.SimpleQueue()
    sub = session.declare_subscriber(
        keys.SPEECH_COMMAND,
        lambda s: got.put(m.SpeechCommand.model_validate_json(s.payload.to_bytes())),
    )
    try:
        yield session, got
    finally:
        sub.undeclare()
        session.close()


def _counters(session: zenoh.Session) -> dict[str, int]:
    return request(session, keys.status("speech"), None, m.StatusInfo, timeout=5.0).counters


def _settled(session: zenoh.Session, timeout: float = 60.0) -> dict[str, int]:
    """The speech service's counters once it has taken every audio chunk it received
    and the count stopped growing (not a fixed sleep: the machine may be loaded)."""
    deadline = time.monotonic() + timeout
    last: dict[str, int] = {}
    key = keys.AUDIO_ALL
    while time.monotonic() < deadline:
        c = _counters(session)
        audio = {k: v for k, v in c.items() if k.startswith("audio/")}  # relative to the cell
        done = sum(c.get(f"{key}:{w}", 0) for w in ("handled", "rejected", "errors", "dropped"))
        if done >= c.get(f"{key}:received", 0) and audio == last:
            return c
        last = audio
        time.sleep(0.2)
    raise AssertionError(f"the speech service did not settle within {timeout:g} s: {last}")


def _drain(
    q: queue.SimpleQueue[m.SpeechCommand], expect: int, timeout: float = 60.0
) -> list[m.SpeechCommand]:
    """The commands published: waits for ``expect`` of them (at most ``timeout``), then
    half a second more for any that should not be there."""
    out: list[m.SpeechCommand] = []
    deadline = time.monotonic() + timeout
    while len(out) < expect and time.monotonic() < deadline:
        with contextlib.suppress(queue.Empty):
            out.append(q.get(timeout=0.05))
    quiet = time.monotonic() + 0.5
    while time.monotonic() < quiet:
        with contextlib.suppress(queue.Empty):
            out.append(q.get(timeout=0.05))
    return out


def test_commands_over_zenoh_and_nothing_else(bus, speech_service) -> None:  # type: ignore[no-untyped-def]
    session, got = bus
    pub = AudioPublisher(session, "t1")
    rate = 22050
    parts = [
        synth.speak("비상 정지"),
        synth.speak("안녕하세요 오늘 날씨가 좋네요"),
        synth.speak("녹화 시작", variant=synth.VARIANTS[2]),
    ]
    pcm = np.concatenate([p.pcm for p in parts])
    t0 = time.time()
    stream_pcm(pub, pcm, rate, realtime=False)  # the service needs no pacing
    cmds = _drain(got, 2)
    assert [(c.command, c.phrase) for c in cmds] == [
        (m.VoiceCommand.HALT, "비상 정지"),
        (m.VoiceCommand.RECORD, "녹화 시작"),
    ]
    halt, rec = cmds
    assert halt.source == "t1" and halt.language == "ko" and 0.7 <= halt.confidence <= 1.0
    assert 0.0 < halt.t_start_s < halt.t_end_s < len(parts[0].pcm) / rate
    start_rec = (len(parts[0].pcm) + len(parts[1].pcm)) / rate
    assert start_rec < rec.t_start_s < rec.t_end_s < len(pcm) / rate
    assert t0 <= halt.stamp_s <= time.time()


def test_an_unfinished_utterance_is_flushed_when_the_source_goes_quiet(bus) -> None:  # type: ignore[no-untyped-def]
    session, got = bus
    pub = AudioPublisher(session, "t2")
    a = synth.synthesize("위치 모드", "ko")  # no trailing silence: the stream just stops
    stream_pcm(pub, a.pcm, a.sample_rate_hz, realtime=False)
    assert [c.command for c in _drain(got, 1)] == [m.VoiceCommand.POSITION]


def test_bad_chunks_are_rejected_and_counted_and_the_service_keeps_running(bus) -> None:  # type: ignore[no-untyped-def]
    session, got = bus
    before = _counters(session)
    pub = AudioPublisher(session, "t3")
    pcm = m.Int16Array.encode(np.zeros(1600, np.int16))
    good = {
        "source": "t3",
        "seq": 0,
        "stamp_s": 1.0,
        "sample_rate_hz": 16000,
        "channels": 1,
        "pcm": json.loads(pcm.model_dump_json()),
    }
    bad = [
        b"\x00\xffnot json",
        b"{}",
        json.dumps(good | {"channels": 2}).encode(),  # stereo
        json.dumps(good | {"sample_rate_hz": 8000}).encode(),  # wrong rate
        json.dumps(good | {"source": "other"}).encode(),  # source does not match the key
        json.dumps(good | {"pcm": {"dtype": "<i2", "shape": [3], "data": "!!"}}).encode(),
        json.dumps(good | {"pcm": {"dtype": "<f8", "shape": [1], "data": "AAAAAAAAAAA="}}).encode(),
        json.dumps(good | {"sample_rate_hz": float("nan")}).encode(),
    ]
    for data in bad:
        pub.put_raw(data)
    after = _settled(session)
    key = keys.AUDIO_ALL
    assert after.get(f"{key}:rejected", 0) - before.get(f"{key}:rejected", 0) == len(bad)
    # Still serving: a command on the same source right after the garbage.
    a = synth.speak("취소 해")
    stream_pcm(pub, a.pcm, a.sample_rate_hz, realtime=False)
    assert [c.command for c in _drain(got, 1)] == [m.VoiceCommand.UNDO]
    # A sequence gap is counted as lost audio (the recogniser goes on).
    pub.seq += 5
    pub.put(np.zeros(1600, np.int16), a.sample_rate_hz)
    assert _settled(session).get(f"{keys.audio('t3')}:lost", 0) >= 1
    # A repeated seq is rejected; a seq going back means the source restarted: new stream.
    rejected = _settled(session).get(f"{keys.AUDIO_ALL}:rejected", 0)
    pub.seq -= 1
    pub.put(np.zeros(1600, np.int16), a.sample_rate_hz)
    assert _settled(session).get(f"{keys.AUDIO_ALL}:rejected", 0) == rejected + 1
    pub.seq = 0
    stream_pcm(pub, a.pcm, a.sample_rate_hz, realtime=False)
    assert [c.command for c in _drain(got, 1)] == [m.VoiceCommand.UNDO]


def test_noise_on_the_stream_gives_no_command(bus) -> None:  # type: ignore[no-untyped-def]
    session, got = bus
    pub = AudioPublisher(session, "t4")
    stream_pcm(pub, synth.noise(4.0, 16000, -20.0, seed=5, kind="babble"), 16000, realtime=False)
    _settled(session)
    assert _drain(got, 0) == []


def test_lap_mic_publishes_a_wav_file(bus, speech_service, speech_dir) -> None:  # type: ignore[no-untyped-def]
    _, got = bus
    a = synth.speak("생산 운전", variant=synth.VARIANTS[2])
    path = speech_dir / "produce.wav"
    write_wav(path, a.pcm, a.sample_rate_hz)
    proc = subprocess.run(
        [
            *lap_command(
                "mic",
                "--wav",
                str(path),
                "--name",
                "cli",
                "--fast",
                "--json",
                "--connect",
                speech_service.router.endpoint,
            )
        ],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout)
    assert summary["key"] == "lap/default/audio/cli" and summary["chunks"] > 10
    cmds = _drain(got, 1)
    assert [(c.command, c.source) for c in cmds] == [(m.VoiceCommand.PRODUCE, "cli")]


def test_lap_mic_errors(speech_dir) -> None:  # type: ignore[no-untyped-def]
    bad = speech_dir / "stereo.wav"
    import wave

    with wave.open(str(bad), "wb") as w:
        w.setnchannels(2)
        w.setsampwidth(2)
        w.setframerate(16000)
        w.writeframes(bytes(6400))
    for args, message in [
        (["--wav", str(bad)], "2 channels"),
        (["--name", "a/b"], "audio source 'a/b' is not a valid name"),
        (["--rate", "8000"], "8000 Hz is outside"),
    ]:
        proc = subprocess.run(
            [*lap_command("mic", *args)], capture_output=True, text=True, timeout=60, check=False
        )
        assert proc.returncode == 1 and message in proc.stderr, proc.stderr


@pytest.mark.filterwarnings("ignore:RRD file has no footer")
def test_the_commands_are_in_the_rerun_recording(speech_service, bus) -> None:  # type: ignore[no-untyped-def]
    """Runs last in this module: stops nothing itself, reads the file the service flushed."""
    session, got = bus
    pub = AudioPublisher(session, "t5")
    a = synth.speak("정지 정지")
    stream_pcm(pub, a.pcm, a.sample_rate_hz, realtime=False)
    assert [c.command for c in _drain(got, 1)] == [m.VoiceCommand.HALT]
    path = speech_service.recordings / speech_service.session_id / "speech.rrd"
    deadline = time.monotonic() + 10
    texts: list[str] = []
    while time.monotonic() < deadline:
        try:
            texts = recording.read_rrd([path]).texts(recording.COMMANDS)
        except (KeyError, ValueError, OSError):
            texts = []
        if any("정지 정지" in t for t in texts):
            break
        time.sleep(0.5)
    assert any(t.startswith("voice: halt ('정지 정지'") for t in texts), texts
    assert sys.executable


def test_every_command_taken_or_refused_is_answered_with_a_tone(  # type: ignore[no-untyped-def]
    speech_service, tmp_path
) -> None:
    """The learning service's events → a tone on lap/<cell>/speech/feedback → ``lap speaker``
    writes it (headless): taken, refused, halt; events that answer no command are silent."""
    from services.speech import feedback

    out = tmp_path / "heard"
    env = {"LAP_ZENOH_CONNECT": speech_service.router.endpoint}
    speaker = subprocess.Popen(
        [*lap_command(), "speaker", "--wav", str(out), "--count", "3", "--seconds", "60",
         "--json"], env={**__import__("os").environ, **env}, stdout=subprocess.PIPE,
        stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        session = zenoh.open(client_config([speech_service.router.endpoint], env={}))
        try:
            assert speaker.stderr is not None
            assert "listening on" in speaker.stderr.readline()  # its subscriber is declared
            # ... and known to the router (declarations travel apart from data: on a loaded
            # machine the first tone went out before it was, and was lost): a publisher of
            # ours on the key matches only the speaker's subscriber
            probe = session.declare_publisher(keys.SPEECH_FEEDBACK)
            deadline = time.monotonic() + 30
            while not probe.matching_status.matching:
                assert time.monotonic() < deadline, "lap speaker's subscriber never matched"
                time.sleep(0.02)
            probe.undeclare()  # type: ignore[no-untyped-call]
            events = [
                ("state", "run", "running L1 of eight"),
                ("state", None, "run completed"),  # no command: no tone
                ("rejected", "position", "position: not possible while idle"),
                ("state", "halt", "halted (voice command halt) while running"),
            ]
            for kind, command, text in events:
                ev = m.LearningEvent(kind=kind, state="idle", message=text, command=command,  # type: ignore[arg-type]
                                     stamp_s=time.time())  # fmt: skip
                session.put(keys.LEARNING_EVENT, ev.model_dump_json())
        finally:
            session.close()
        stdout, _ = speaker.communicate(timeout=90)
    finally:
        if speaker.poll() is None:
            speaker.kill()
    assert speaker.returncode == 0
    heard = json.loads(stdout)["feedback"]
    assert [(h["kind"], h["command"]) for h in heard] == [
        ("taken", "run"), ("refused", "position"), ("halt", "halt")]  # fmt: skip
    assert "not possible while idle" in heard[1]["text"]
    assert heard[1]["spoken"] == "지금 불가, 대기 중 입니다"  # a refusal says the state
    assert heard[0]["spoken"] == heard[2]["spoken"] == ""  # a tone says it all
    files = sorted(p.name for p in out.glob("*.wav"))
    assert files == ["0001-taken-run.wav", "0002-refused-position.wav", "0003-halt-halt.wav"]
    from services.speech.audio import read_wav

    tone = read_wav(out / files[1])
    refused = feedback.tone("refused")
    assert np.array_equal(tone.pcm[: len(refused)], refused)  # the tone, then the words
    assert len(tone.pcm) > len(refused) + feedback.TONE_RATE_HZ // 2
    assert np.array_equal(read_wav(out / files[0]).pcm, feedback.tone("taken"))


def test_the_tones_are_short_distinct_and_click_free() -> None:
    from services.speech import feedback

    taken, refused = feedback.tone("taken"), feedback.tone("refused")
    for pcm in (taken, refused, feedback.tone("halt")):
        assert len(pcm) / feedback.TONE_RATE_HZ < 0.4  # short: hands on the arm
        assert abs(int(pcm[0])) < 50 and abs(int(pcm[-1])) < 50  # ramps: no click
        assert np.abs(pcm).max() <= 0.31 * 32767
    spec = np.abs(np.fft.rfft(taken.astype(float)))
    freqs = np.fft.rfftfreq(taken.size, 1 / feedback.TONE_RATE_HZ)
    assert 600 < freqs[np.argmax(spec)] < 900  # rising 660 → 880 Hz
    spec_r = np.abs(np.fft.rfft(refused.astype(float)))
    assert 300 < np.fft.rfftfreq(refused.size, 1 / feedback.TONE_RATE_HZ)[np.argmax(spec_r)] < 460
    assert feedback.kind_of("learned", "stop-record") == "taken"
    assert feedback.kind_of("rejected", "run") == "refused"
    assert feedback.kind_of("state", None) is None
    with pytest.raises(ValueError, match="unknown feedback kind"):
        feedback.tone("maybe")
