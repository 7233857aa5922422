"""The service registry: every service ``lap up`` (and compose) starts, in start order.

Each entry runs as ``python -m <module> [args]`` on :class:`lap_common.bus.runtime.Service`.
A service reads its Zenoh endpoint from ``LAP_ZENOH_CONNECT``, its session from
``LAP_SESSION``, and writes under ``LAP_DATA_DIR`` and ``LAP_RECORDINGS_DIR`` (all set by
``lap up``). Data only: the bus layer names the services' modules, never imports them.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class ServiceEntry:
    name: str
    #: Run as ``python -m <module> [args]``.
    module: str
    description: str = ""
    args: tuple[str, ...] = ()


#: Every service ``lap up`` starts, in start order.
SERVICES: list[ServiceEntry] = [
    ServiceEntry(
        "robot-sim",
        "services.robot_sim",
        "MuJoCo iiwa 14: position, impedance and free-drive modes, execution, state",
    ),
    ServiceEntry("speech", "services.speech", "Vosk voice commands: audio/* -> speech/command"),
    ServiceEntry(
        "learning",
        "services.learning",
        "phases 1-2: teach, adapt (DTW, re-learn, splice), versioned skill store",
    ),
    ServiceEntry(
        "executor", "services.executor", "phase 3: production runs at optimised speed, halt"
    ),
]
