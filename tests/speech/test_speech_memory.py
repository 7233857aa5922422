"""The speech service's memory under a flood of bad audio (issue 15: RSS <= 600 MB).

The real service process over real Zenoh (``speech_service``: a router on 127.0.0.1,
multicast scouting off) gets chunks at the largest size the bus accepts (1 MiB of JSON,
~98 s of audio at 16 kHz) from more sources than ``MAX_SOURCES`` (churning), at sample
rates that need resampling (coprime ones need the largest filter tables), holding white
noise, full-scale noise, silence and a tone that never pauses. Its resident memory is
sampled all along and must stay below the goal; afterwards it still answers its status
and recognises a command. Before the decoder bound (``Settings.max_segment_s``) and the
pack-only word list (``grammar_view``) it reached 665 MB in these 30 s (744 MB after
4.5 min of such chunks).
"""

from __future__ import annotations

import base64
import json
import queue
import threading
import time

import numpy as np
import pytest
import zenoh

from lap_common.bus import keys
from lap_common.bus import messages as m
from lap_common.bus.runtime import request
from lap_common.bus.zenoh_config import client_config
from lap_common.tools.speech import synth
from services.speech.service import MAX_SOURCES

#: The goal (docs/speech.md), MB as the project counts them (VmRSS KiB / 1024).
GOAL_MB = 600.0
FLOOD_S = 30.0
RATES = (16000, 16001, 22050, 24000, 32000, 44100, 47999, 48000)
KINDS = ("noise", "silence", "tone", "loud")
#: Samples in a chunk that just fits the audio key's payload limit.
MAX_SAMPLES = (keys.AUDIO.max_bytes - 512) * 3 // 4 // 2


def _rss_mb(pid: int) -> float:
    with open(f"/proc/{pid}/status", encoding="ascii") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    raise AssertionError("no VmRSS")


def _signal(kind: str, n: int, rate: int, rng: np.random.Generator) -> np.ndarray:
    if kind == "noise":
        return (rng.standard_normal(n) * 4000).clip(-32768, 32767).astype(np.int16)
    if kind == "loud":
        return rng.integers(-32768, 32767, n, dtype=np.int16)
    if kind == "silence":
        return np.zeros(n, np.int16)
    t = np.arange(n) / rate  # a warbling voiced tone: one utterance that never pauses
    f = 150 + 60 * np.sin(2 * np.pi * 3 * t)
    tone = 8000 * np.sin(2 * np.pi * np.cumsum(f) / rate) * (1 + 0.5 * np.sin(2 * np.pi * 4 * t))
    return tone.astype(np.int16)


def _chunk(source: str, seq: int, rate: int, b64: str, n: int) -> bytes:
    pcm = {"dtype": "<i2", "shape": [n], "data": b64}
    msg = {"source": source, "seq": seq, "stamp_s": time.time(), "sample_rate_hz": rate}
    return json.dumps(msg | {"channels": 1, "pcm": pcm}).encode()


def _settle(session: zenoh.Session, timeout: float = 30.0) -> None:
    """Wait until the service has taken every audio chunk it received."""
    deadline = time.monotonic() + timeout
    key = keys.AUDIO_ALL
    while time.monotonic() < deadline:
        c = request(session, keys.status("speech"), None, m.StatusInfo, timeout=10.0).counters
        done = sum(c.get(f"{key}:{w}", 0) for w in ("handled", "rejected", "errors", "dropped"))
        if done >= c.get(f"{key}:received", 0):
            return
        time.sleep(0.1)


@pytest.mark.slow  # ~40 s: a 30 s flood, then a command
def test_rss_stays_below_the_goal_under_a_flood_of_bad_audio(speech_service) -> None:  # type: ignore[no-untyped-def]
    pid = speech_service.pid
    session = zenoh.open(client_config([speech_service.router.endpoint], env={}))
    got: queue.SimpleQueue[m.SpeechCommand] = queue.SimpleQueue()
    sub = session.declare_subscriber(
        keys.SPEECH_COMMAND,
        lambda s: got.put(m.SpeechCommand.model_validate_json(s.payload.to_bytes())),
    )
    readings: list[float] = []
    done = threading.Event()

    def sample() -> None:
        while not done.is_set():
            readings.append(_rss_mb(pid))
            time.sleep(0.1)

    sampler = threading.Thread(target=sample, daemon=True)
    try:
        idle = _rss_mb(pid)
        sampler.start()
        rng = np.random.default_rng(15)
        payloads: dict[tuple[str, int], str] = {}
        seqs: dict[str, int] = {}
        t0 = time.monotonic()
        i = 0
        while time.monotonic() - t0 < FLOOD_S:
            source = f"flood{i % (MAX_SOURCES + 8)}"  # more sources than the service keeps
            rate, kind = RATES[i % len(RATES)], KINDS[(i // len(RATES)) % len(KINDS)]
            if (kind, rate) not in payloads:
                pcm = _signal(kind, MAX_SAMPLES, rate, rng)
                payloads[kind, rate] = base64.b64encode(pcm.astype("<i2").tobytes()).decode()
            seq = seqs[source] = seqs.get(source, -1) + 1
            data = _chunk(source, seq, rate, payloads[kind, rate], MAX_SAMPLES)
            assert len(data) <= keys.AUDIO.max_bytes
            session.put(keys.audio(source), data, congestion_control=zenoh.CongestionControl.BLOCK)
            i += 1
            if i % 4 == 0:  # a backlog of at most a few chunks: the flood ends on time
                _settle(session)
        _settle(session)
        done.set()
        sampler.join()
        peak = max(readings)
        print(f"{i} chunks ({i * MAX_SAMPLES / 1e6:.0f} M samples) in {FLOOD_S:g} s; RSS "
              f"idle {idle:.0f} MB, peak {peak:.0f} MB, after {readings[-1]:.0f} MB")  # fmt: skip
        assert i >= len(RATES), "the flood hardly ran"
        assert peak < GOAL_MB, (idle, peak)
        # Still up and recognising, on a fresh source, promptly.
        info = request(session, keys.status("speech"), m.StatusRequest(), m.StatusInfo)
        assert info.name == "speech"
        a = synth.speak("비상 정지")
        pcm = base64.b64encode(a.pcm.astype("<i2").tobytes()).decode()
        sent = time.monotonic()
        session.put(keys.audio("after"), _chunk("after", 0, a.sample_rate_hz, pcm, len(a.pcm)))
        # (the flood's own streams may still end an utterance: their commands are not the
        # one asked for here; false commands from noise are issue 15's item 3)
        cmd = got.get(timeout=10.0)
        while cmd.source != "after":
            cmd = got.get(timeout=max(0.1, sent + 10.0 - time.monotonic()))
        assert cmd.command == m.VoiceCommand.HALT
        assert time.monotonic() - sent < 5.0
    finally:
        done.set()
        sub.undeclare()
        session.close()
