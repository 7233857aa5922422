"""The speech service: audio in (Zenoh streams, a WAV file, a microphone), commands out.

``python -m services.speech [--lang ko] [--wav FILE] [--mic [--device D]]``

- Subscribes to ``lap/<cell>/audio/*`` (every source gets its own recogniser stream; the model
  is loaded once and shared). A chunk that is not a valid :class:`AudioChunk`, is not
  mono, has a rate outside 16..48 kHz or names another source than its key is rejected and
  counted (``rejected``); the service keeps running. A sequence gap is counted (``lost``).
- Publishes every command on ``lap/<cell>/speech/command`` (:class:`SpeechCommand`) and logs it
  to the session's Rerun recording (``commands`` text log; a marker per command on
  ``speech/<source>`` over the ``audio`` and ``wall_time`` timelines).
- A source that stops sending mid-utterance has its utterance finished after
  ``IDLE_FLUSH_S`` (a ticker thread); a source silent for ``FORGET_S`` is forgotten.
"""

from __future__ import annotations

import argparse
import logging
import queue
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from lap_common.bus import keys, recording
from lap_common.bus.messages import (
    AudioChunk,
    Feedback,
    Int16Array,
    LearningEvent,
    SpeechCommand,
    VoiceCommand,
)
from lap_common.bus.runtime import Service, TypedPublisher, configure_logging
from services.speech.audio import AudioError, Pcm, check_channels, check_rate, read_wav
from services.speech.packs import chosen_language
from services.speech.recognizer import CommandStream, Detection, Engine, engine_for

log = logging.getLogger("speech")

NAME = "speech"
#: A source silent this long (s) mid-utterance has its utterance finished.
IDLE_FLUSH_S = 0.4
#: A source silent this long (s) is forgotten (its recogniser freed).
FORGET_S = 60.0
#: Recognisers at once (sources); a new source beyond them replaces the least recently
#: heard one. Each live one holds ~2.6 MB (Vosk's decoder, at most
#: ``Settings.max_segment_s`` of features, a resampler table for its rate): 8 keep the
#: service under its 600 MB goal in a flood (docs/speech.md); a cell has one or two
#: microphones. It was 32.
MAX_SOURCES = 8
#: A spoken answer may start playing this long after it was published and the sound of
#: the speaker reach the microphone this late (network, sound buffers), s.
QUIET_MARGIN_S = 0.5
#: A chunk's own time stamp is trusted for the quiet windows when it is this close to the
#: service's clock, s (else the time it arrived: a source whose clock is off).
STAMP_TRUST_S = 2.0


@dataclass
class _Source:
    stream: CommandStream
    last_seq: int
    last_rx: float
    #: stream-time spans (s) of audio that came while a spoken answer played
    quiet: deque[tuple[float, float]] = field(default_factory=lambda: deque(maxlen=64))


class SpeechEngine:
    """Streams per source, publishing what they recognise. Thread-safe."""

    def __init__(
        self,
        engine: Engine,
        publish: Any,  # Callable[[SpeechCommand], None]
        *,
        rec: Any = None,  # rr.RecordingStream | None
        counters: Any = None,  # lap_common.bus.runtime.Counters | None
    ):
        self.engine = engine
        self._publish = publish
        self._rec = rec
        self._counters = counters
        self._lock = threading.Lock()
        self._sources: dict[str, _Source] = {}
        #: UNIX times (start, end) while a spoken answer plays (:meth:`quiet`)
        self._quiet: deque[tuple[float, float]] = deque(maxlen=16)

    def quiet(self, seconds: float, start_s: float | None = None) -> None:
        """A spoken answer plays now for ``seconds``: every command but ``halt`` heard in
        audio that arrives meanwhile (plus :data:`QUIET_MARGIN_S`) is ignored, so that a
        speaker beside the microphone cannot make one. ``halt`` never is (a safety stop)."""
        t0 = time.time() if start_s is None else start_s
        with self._lock:
            self._quiet.append((t0, t0 + seconds + QUIET_MARGIN_S))

    def _in_quiet(self, t_end: float, duration: float) -> bool:
        return any(a < t_end and t_end - duration < b for a, b in self._quiet)

    # -------------------------------------------------------------- input

    def on_chunk(self, msg: AudioChunk, key: str) -> None:
        """A chunk from ``lap/<cell>/audio/<source>`` (subscriber worker thread)."""
        source = keys.last_chunk(key)
        if msg.source != source:
            raise AudioError(f"chunk names source {msg.source!r} but came on {key}")
        check_channels(msg.channels, key)
        check_rate(msg.sample_rate_hz, key)
        self.feed(source, msg.pcm.array, msg.sample_rate_hz, msg.seq, msg.stamp_s)

    def feed(
        self,
        source: str,
        pcm: Pcm,
        rate: int,
        seq: int | None = None,
        stamp_s: float | None = None,
    ) -> list[Detection]:
        """Samples of ``source``; ``stamp_s``: UNIX time they were sent (default: now)."""
        now = time.monotonic()
        wall = time.time()
        if stamp_s is None or abs(stamp_s - wall) > STAMP_TRUST_S:
            stamp_s = wall
        with self._lock:
            src = self._sources.get(source)
            dets: list[Detection] = []
            if src is not None and seq is not None and seq == src.last_seq:
                raise AudioError(f"{source}: chunk seq {seq} repeated")
            if src is not None and src.stream.rate != rate:
                log.warning(
                    "%s: sample rate changed %d -> %d Hz: new stream", source, src.stream.rate, rate
                )
                dets += src.stream.flush()
                src = None
            elif src is not None and seq is not None and seq < src.last_seq:
                log.warning(
                    "%s: seq went back %d -> %d (source restarted): new stream",
                    source,
                    src.last_seq,
                    seq,
                )
                dets += src.stream.flush()
                src = None
            if src is None:
                if len(self._sources) >= MAX_SOURCES:
                    self._forget(now, force=True)
                src = _Source(self.engine.stream(rate), -1 if seq is None else seq - 1, now)
                self._sources[source] = src
                log.info("new audio source %s (%d Hz)", source, rate)
            if seq is not None:
                if seq > src.last_seq + 1 and self._counters is not None:
                    self._counters.inc(keys.audio(source), "lost", seq - src.last_seq - 1)
                src.last_seq = seq
            src.last_rx = now
            t0 = src.stream.received / rate
            if self._quiet and self._in_quiet(stamp_s, len(pcm) / rate):
                src.quiet.append((t0, t0 + len(pcm) / rate))
            dets += src.stream.feed(np.asarray(pcm, dtype=np.int16))
            return self._deliver(dets, source, src)

    def finish(self, source: str) -> list[Detection]:
        """The source ended (end of a WAV file): decode what is left."""
        with self._lock:
            src = self._sources.pop(source, None)
            if src is None:
                return []
            return self._deliver(src.stream.flush(), source, src)

    def tick(self) -> None:
        """Finish utterances of sources that went quiet; forget long-silent sources."""
        now = time.monotonic()
        with self._lock:
            for source, src in self._sources.items():
                if src.stream.in_utterance and now - src.last_rx >= IDLE_FLUSH_S:
                    self._deliver(src.stream.idle_flush(), source, src)
            self._forget(now)

    def _forget(self, now: float, force: bool = False) -> None:
        old = [s for s, src in self._sources.items() if now - src.last_rx >= FORGET_S]
        if force and not old and self._sources:
            old = [min(self._sources, key=lambda s: self._sources[s].last_rx)]
        for s in old:
            del self._sources[s]
            log.info("forgot audio source %s", s)

    # -------------------------------------------------------------- output

    def _deliver(self, dets: list[Detection], source: str, src: _Source) -> list[Detection]:
        """Publish ``dets``, but not a command (other than halt) heard while a spoken
        answer played; returns the ones published."""
        out = []
        for det in dets:
            heard_answer = any(a < det.t_end and det.t_start < b for a, b in src.quiet)
            if heard_answer and det.command is not VoiceCommand.HALT:
                log.info("ignored %s (%r) from %s at %.2f-%.2f s: heard while an answer "
                         "played", det.command.value, det.phrase, source, det.t_start,
                         det.t_end)  # fmt: skip
                if self._counters is not None:
                    self._counters.inc("feedback", "ignored")
                continue
            self._emit(det, source)
            out.append(det)
        return out

    def _emit(self, det: Detection, source: str) -> None:
        stamp = time.time()
        msg = SpeechCommand(
            command=det.command,
            phrase=det.phrase,
            confidence=min(1.0, max(0.0, det.confidence)),
            language=self.engine.pack.language,
            t_start_s=max(0.0, det.t_start),
            t_end_s=max(det.t_end, det.t_start, 0.0),
            source=source,
            stamp_s=stamp,
            early=det.early,
        )
        self._publish(msg)
        log.info(
            "command %s (%r, confidence %.2f) from %s at %.2f-%.2f s",
            det.command.value,
            det.phrase,
            det.confidence,
            source,
            det.t_start,
            det.t_end,
        )
        if self._rec is not None:
            import rerun as rr

            self._rec.set_time("wall_time", timestamp=stamp)
            self._rec.set_time("audio", duration=det.t_end)
            recording.log_command(
                self._rec,
                f"voice: {det.command.value} ({det.phrase!r}, {det.confidence:.2f}, {source})",
            )
            self._rec.log(recording.entity("speech", source), rr.Scalars([det.confidence]))


# ------------------------------------------------------------------ feedback


class FeedbackTones:
    """Answers every learning event that names a command with a tone on
    ``lap/<cell>/speech/feedback`` (:mod:`services.speech.feedback`), followed by a few spoken
    words in the pack's language where a tone cannot say it (which skill, its version,
    the state), and logs it. While spoken words play, ``speech`` (the
    :class:`SpeechEngine`) ignores every command but halt."""

    def __init__(
        self, put: Any, rec: Any = None, words: Any = None, speech: SpeechEngine | None = None
    ) -> None:
        from services.speech import feedback

        self._put = put
        self._rec = rec
        self._words = words  # the pack's FeedbackWords (None: tones only)
        self._speech = speech
        self._tones = {k: Int16Array.encode(feedback.tone(k)) for k in feedback.TONES}
        self._rate = feedback.TONE_RATE_HZ

    def on_event(self, ev: LearningEvent, _key: str) -> None:
        from services.speech import feedback

        kind = feedback.kind_of(ev.kind, ev.command)
        if kind is None or ev.command is None:
            return
        text = f"{ev.command}: {ev.message}" if ev.message else ev.command
        spoken = feedback.spoken_text(ev, self._words)[:500]
        pcm = self._tones[kind]
        if spoken:
            try:
                words = feedback.speak(spoken, self._words.voice, self._rate)
            except feedback.SpeakError as exc:
                log.error("spoken feedback %r: %s (the tone only)", spoken, exc)
                spoken = ""
            else:
                pcm = Int16Array.encode(feedback.answer(kind, words, self._rate))
        msg = Feedback(kind=kind, command=ev.command, text=text[:4096], spoken=spoken,
                       stamp_s=time.time(), sample_rate_hz=self._rate, pcm=pcm)  # fmt: skip
        if spoken and self._speech is not None:
            self._speech.quiet(len(pcm.array) / self._rate, msg.stamp_s)
        self._put(msg)
        said = f" (said: {spoken})" if spoken else ""
        log.info("feedback %s: %s%s", kind, text, said)
        if self._rec is not None:
            self._rec.set_time("wall_time", timestamp=msg.stamp_s)
            recording.log_command(self._rec, f"feedback ({kind}): {text}{said}",
                                  "WARN" if kind == "refused" else "INFO")  # fmt: skip


# ------------------------------------------------------------------ local sources


def play_wav(engine: SpeechEngine, path: Path, source: str = "wav", realtime: bool = True) -> None:
    """Feed a WAV file as source ``source`` (paced in real time unless ``realtime=False``)."""
    audio = read_wav(path)
    step = max(1, audio.sample_rate_hz // 20)
    t0 = time.monotonic()
    for i in range(0, len(audio.pcm), step):
        engine.feed(source, audio.pcm[i : i + step], audio.sample_rate_hz)
        if realtime:
            delay = t0 + (i + step) / audio.sample_rate_hz - time.monotonic()
            if delay > 0:
                time.sleep(delay)
    engine.finish(source)


def run_mic(engine: SpeechEngine, stop: threading.Event, device: str | None, rate: int) -> None:
    """The microphone as source ``mic`` until ``stop`` (sounddevice, imported lazily)."""
    from services.speech.mic import open_input

    q: queue.SimpleQueue[Pcm] = queue.SimpleQueue()
    with open_input(q.put, device=device, rate=rate):
        while not stop.is_set():
            try:
                block = q.get(timeout=0.2)
            except queue.Empty:
                continue
            engine.feed("mic", block, rate)


# ------------------------------------------------------------------ main


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m services.speech", description=__doc__)
    p.add_argument("--lang", default=None, help="language pack (default LAP_SPEECH_LANG or ko)")
    p.add_argument("--wav", type=Path, help="also recognise this WAV file (source 'wav')")
    p.add_argument(
        "--mic", action="store_true", help="also listen to the microphone (source 'mic')"
    )
    p.add_argument("--device", default=None, help="sounddevice input device (name or index)")
    p.add_argument("--rate", type=int, default=16000, help="microphone sample rate, Hz")
    p.add_argument("--no-recording", action="store_true", help="no Rerun recording")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:

    args = parse_args(argv)
    configure_logging(NAME)
    lang = chosen_language(args.lang)
    engine = engine_for(lang)  # loads the model once, before going on the bus
    log.info(
        "language %s, model %s (%s), grammar %s",
        lang,
        engine.info.path,
        engine.info.origin,
        engine.grammar,
    )
    rec = None if args.no_recording else recording.open_recording(NAME, blueprint=False)
    try:
        with Service(NAME, announce=False) as svc:  # announced by run(), once ready
            pub: TypedPublisher[SpeechCommand] = svc.publisher(keys.SPEECH_COMMAND, SpeechCommand)
            speech = SpeechEngine(engine, pub.put, rec=rec, counters=svc.counters)
            svc.subscribe(keys.AUDIO_ALL, AudioChunk, speech.on_chunk)
            fb: TypedPublisher[Feedback] = svc.publisher(keys.SPEECH_FEEDBACK, Feedback)
            tones = FeedbackTones(fb.put, rec, engine.pack.feedback, speech)
            # a tone per command: 4 events waiting at most (at the key's 16 MiB each; its
            # own queue bound, 256 MiB, is for consumers that want every event)
            svc.subscribe(keys.LEARNING_EVENT, LearningEvent, tones.on_event, queue_size=4)
            stop = threading.Event()
            threads = [threading.Thread(target=_ticker, args=(svc, speech), daemon=True)]
            if args.wav is not None:
                threads.append(threading.Thread(target=_wav, args=(speech, args.wav), daemon=True))
            if args.mic:
                threads.append(
                    threading.Thread(
                        target=_mic, args=(speech, stop, args.device, args.rate), daemon=True
                    )
                )
            for t in threads:
                t.start()
            svc.run()
            stop.set()
    finally:
        if rec is not None:
            recording.close_recording(rec)
    return 0


def _mic(speech: SpeechEngine, stop: threading.Event, device: str | None, rate: int) -> None:
    from services.speech.mic import MicError

    try:
        run_mic(speech, stop, device, rate)
    except MicError as exc:
        log.error("microphone: %s", exc)


def _ticker(svc: Service, speech: SpeechEngine) -> None:
    while not svc.stopping:
        time.sleep(0.05)
        speech.tick()


def _wav(speech: SpeechEngine, path: Path) -> None:
    try:
        play_wav(speech, path)
    except AudioError as exc:
        log.error("%s", exc)
