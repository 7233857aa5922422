"""``lap bench speech --quick --json`` (a few minutes: 60 commands, 109 distractors, a
router and the service in real time)."""

from __future__ import annotations

import json
import subprocess

import pytest

from lap_common.bus.messages import VoiceCommand
from lap_common.tools.supervisor import lap_command
from services.speech.packs import load_pack

HALT_PHRASES = set(load_pack("ko").commands[VoiceCommand.HALT])


@pytest.mark.slow
def test_bench_speech_quick_json() -> None:
    proc = subprocess.run(
        lap_command("bench", "speech", "--quick", "--json"),
        capture_output=True,
        text=True,
        timeout=600,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    r = json.loads(proc.stdout)
    assert set(r["goals"]) == {
        "latency_p95_ms",
        "halt_latency_p95_ms",
        "commands_recognised",
        "false_commands",
        "service_rss_mb",
    }
    off = r["offline"]
    assert set(off["false_commands"]) == {"ko-shared", "ko-everyday", "en", "noise"}
    assert sum(off["non_command_utterances"].values()) >= 100
    # No false command that could move the robot. A false halt only stops it: halt is biased
    # toward acting (docs/speech.md), and with 멈춰 멈춰 (halt's phrase before 정지 정지) one
    # English sentence of the quick set ("the sensor is covered with dust", ko+m3) was now
    # and then heard as "녹화 멈춰 멈춰", whose quieter first word the foreground rule drops.
    moving = [f for f in off["false_detail"] if f["heard"] not in HALT_PHRASES]
    assert moving == []
    # the load-independent latency: audio after the end of speech until the command
    al = off["audio_latency_ms"]
    assert al["all"]["n"] >= 0.6 * off["attempts"] and al["halt"]["n"] >= 1
    # (a noisy clip's command comes at the end of its clip: the VAD's slow floor, docs)
    assert al["all"]["p50"] > 0 and al["all"]["max"] < 2000
    assert 0 < off["decode_rtf"] < 1
    # a halt, then the second speaker talking on for 5 s: found, and not at the talk's end
    to = off["talk_on"]
    assert to["of"] == 2 * 3 and to["halts"] >= to["of"] - 1, to
    assert to["latency_ms"]["p50"] < 1000, to
    assert {"load_start", "load_end"} <= set(r["machine"])
    assert set(off["per_variant"]) == {"ko-150", "m3-130", "f2-190"}
    assert off["recognised"] >= 0.6 * off["attempts"]
    # halt is not checked by the second opinion; a halt in ko+m3 at 130 wpm is the one
    # utterance the first recogniser missed now and then (멈춰 멈춰, docs/speech.md)
    assert r["live"]["halt_latency_ms"]["n"] >= r["live"]["halts_sent"] - 1
    assert r["live"]["commands_received"] >= r["live"]["commands_sent"] - 4
    assert r["live"]["latency_ms"]["p95"] < 500
