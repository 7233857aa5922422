"""Reliability: fuzzing, fault and load scenarios against a running stack (tests, bench)."""

from lap_common.bus.registry import SERVICES

#: Every service ``lap up`` starts, by the names of their liveliness tokens.
SERVICE_NAMES: tuple[str, ...] = tuple(s.name for s in SERVICES)
