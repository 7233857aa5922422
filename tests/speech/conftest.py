"""Speech fixtures: the Korean model loaded once, espeak-ng audio synthesised at test time,
a router and the speech service as real subprocesses (multicast scouting off, 127.0.0.1)."""

from __future__ import annotations

import os
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from lap_common.bus import keys
from lap_common.tools.speech import synth
from lap_common.tools.supervisor import (
    Router,
    clean_env,
    router_process,
    spawn,
    stop,
    wait_for_token,
)
from services.speech.audio import write_wav
from services.speech.recognizer import Engine, engine_for

if not synth.have_espeak():
    if os.environ.get("CI"):
        raise RuntimeError("espeak-ng is missing: scripts/setup.sh installs it")
    pytest.skip(
        "espeak-ng is not installed (scripts/setup.sh installs it)", allow_module_level=True
    )


@pytest.fixture(scope="session")
def engine() -> Engine:
    return engine_for("ko")


@pytest.fixture(scope="session")
def speech_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("speech")


@pytest.fixture(scope="session")
def wav(speech_dir: Path):  # type: ignore[no-untyped-def]
    """``wav(text, lang=..., variant=..., name=...)`` → path of a synthesised WAV file."""

    def make(
        text: str,
        lang: str = "ko",
        variant: synth.Variant = synth.VARIANTS[0],
        name: str | None = None,
    ) -> Path:
        a = synth.speak(text, lang, variant)
        path = speech_dir / (name or f"{abs(hash((text, lang, variant.name)))}.wav")
        write_wav(path, a.pcm, a.sample_rate_hz)
        return path

    return make


@pytest.fixture(scope="session")
def router() -> Iterator[Router]:
    env = clean_env()
    with router_process(env=env) as r:
        yield r


@dataclass
class RunningService:
    router: Router
    recordings: Path
    session_id: str
    pid: int


@pytest.fixture(scope="module")
def speech_service(
    router: Router, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[RunningService]:
    rec = tmp_path_factory.mktemp("recordings")
    env = clean_env()
    env.update(
        {
            "LAP_ZENOH_CONNECT": router.endpoint,
            "LAP_RECORDINGS_DIR": str(rec),
            "LAP_SESSION": "test-speech",
            "LAP_SPEECH_LANG": "ko",
        }
    )
    proc = spawn([sys.executable, "-m", "services.speech"], env)
    try:
        wait_for_token(router.endpoint, keys.alive("speech"), timeout=60.0, proc=proc)
        yield RunningService(router, rec, "test-speech", proc.pid)
    finally:
        stop(proc)
