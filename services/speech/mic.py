"""Microphone input (sounddevice, imported lazily: everything else works without PortAudio)
and publishing audio chunks on ``lap/<cell>/audio/<source>``."""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import zenoh

from lap_common.bus import keys
from lap_common.bus import messages as m
from services.speech.audio import Pcm


class MicError(RuntimeError):
    """No sounddevice / PortAudio, or the device cannot be opened."""


def _sounddevice() -> Any:
    try:
        import sounddevice
    except (ImportError, OSError) as exc:  # OSError: the PortAudio library is missing
        raise MicError(
            f"the microphone needs sounddevice and PortAudio (pip install sounddevice; "
            f"apt-get install libportaudio2): {exc}"
        ) from None
    return sounddevice


def list_devices() -> str:
    return str(_sounddevice().query_devices())


@contextlib.contextmanager
def open_input(
    on_block: Callable[[Pcm], None],
    *,
    device: str | None = None,
    rate: int = 16000,
    block_s: float = 0.05,
) -> Iterator[None]:
    """Mono int16 blocks of ``block_s`` from the input device to ``on_block`` (which must
    not block: it runs in PortAudio's thread; give it a queue's put)."""
    sd = _sounddevice()
    dev: str | int | None = int(device) if device is not None and device.isdigit() else device

    def callback(indata: Any, frames: int, t: Any, status: Any) -> None:
        on_block(np.array(indata[:, 0], dtype=np.int16))

    try:
        stream = sd.InputStream(
            samplerate=rate,
            channels=1,
            dtype="int16",
            device=dev,
            blocksize=int(rate * block_s),
            callback=callback,
        )
    except (sd.PortAudioError, ValueError) as exc:
        raise MicError(f"cannot open input device {device or '(default)'}: {exc}") from None
    with stream:
        yield


class AudioPublisher:
    """Publishes :class:`AudioChunk` s of one source on ``lap/<cell>/audio/<source>``."""

    def __init__(self, session: zenoh.Session, source: str):
        self.key = keys.audio(source)
        self.source = source
        qos = keys.qos_for(self.key)
        self._pub = session.declare_publisher(
            self.key,
            encoding=m.encoding_of(m.AudioChunk),
            congestion_control=qos.congestion,
            priority=qos.priority,
            express=qos.express,
        )
        self.seq = 0

    def put(self, pcm: Pcm, rate: int, stamp_s: float | None = None) -> None:
        chunk = m.AudioChunk(
            source=self.source,
            seq=self.seq,
            stamp_s=time.time() if stamp_s is None else stamp_s,
            sample_rate_hz=rate,
            channels=1,
            pcm=m.Int16Array.encode(np.ascontiguousarray(pcm, dtype=np.int16)),
        )
        self._pub.put(m.encode(chunk))
        self.seq += 1

    def put_raw(self, data: bytes) -> None:
        """Publish arbitrary bytes (tests: garbage on the stream)."""
        self._pub.put(data)

    def undeclare(self) -> None:
        self._pub.undeclare()  # type: ignore[no-untyped-call]


def stream_pcm(
    pub: AudioPublisher,
    pcm: Pcm,
    rate: int,
    *,
    block_s: float = 0.05,
    realtime: bool = True,
    on_block: Callable[[int, float], None] | None = None,
) -> None:
    """Publish ``pcm`` in blocks, paced like a live microphone when ``realtime``.

    ``on_block(end_sample, wall_time)`` is called after each block is published.
    """
    step = max(1, int(rate * block_s))
    t0 = time.monotonic()
    for i in range(0, len(pcm), step):
        if realtime:
            delay = t0 + (i + step) / rate - time.monotonic()  # the block's last sample is "now"
            if delay > 0:
                time.sleep(delay)
        pub.put(pcm[i : i + step], rate)
        if on_block is not None:
            on_block(min(i + step, len(pcm)), time.time())
