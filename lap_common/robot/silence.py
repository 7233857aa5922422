"""A robot gone silent: the watch that a robot's commanders (the learning service's runs,
the executor's cycles) keep on its state stream, pure functions of monotonic times.

A robot's token going (within the 3 s liveliness lease) normally says first that it went
away. This is for a robot whose states stopped while its token stayed: a driver hung with
its session alive, or a token a router kept after a cut link (Zenoh routers did that on
cold disconnects: eclipse-zenoh/zenoh#2602). Its states come every 1-4 ms, so seconds
without one mean the motion is out of its commander's sight.
"""

from __future__ import annotations

#: A motion whose robot sent no state for this long, s, is ended by its commander (the
#: robot told to stop).
ROBOT_SILENCE_S = 5.0
#: A watch that slept this much longer than it meant to, s, judges nothing on that tick:
#: its own process was held up, and the states it missed may still be on their way in.
OVERSLEPT_S = 1.0


def check_limit(limit_s: float | None) -> float | None:
    """``limit_s`` (s; None: no watch) when it is a usable silence limit; ValueError if not."""
    if limit_s is not None and not limit_s > 0:
        raise ValueError(f"robot_silence_s must be > 0 s, not {limit_s}")
    return limit_s


def robot_silence(
    since_s: float, last_state_s: float | None, now_s: float, limit_s: float
) -> float | None:
    """How long the robot has sent no state during a motion, s, once that is over
    ``limit_s``; else None. ``since_s``: when the motion was first seen (silence before it
    does not count); ``last_state_s``: the last state's arrival (None: none yet); all
    ``time.monotonic()`` seconds."""
    last = since_s if last_state_s is None else max(since_s, last_state_s)
    silent = now_s - last
    return silent if silent > limit_s else None


def overslept(previous_s: float, now_s: float, period_s: float) -> bool:
    """Did a watch that looks every ``period_s`` wake more than :data:`OVERSLEPT_S` (or 4
    periods) after its previous look at ``previous_s``?"""
    return now_s - previous_s > max(OVERSLEPT_S, 4 * period_s)
