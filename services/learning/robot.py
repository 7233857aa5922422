"""The robot as the learning service uses it: typed calls on the ``lap/<cell>/robot/*`` keys.

Every refusal or silence becomes a :class:`~services.learning.errors.RobotError` that keeps
the robot's error code (``busy`` while another owner's motion runs, ``invalid_request``
for a path it refuses), so the learning service's reply says what the robot said.
"""

from __future__ import annotations

from typing import Any, Protocol, TypeVar

from pydantic import BaseModel

from lap_common.bus import keys
from lap_common.bus import messages as m
from lap_common.bus.runtime import NoReplyError, RemoteError
from lap_common.core.trajectory import Trajectory
from services.learning.errors import RobotError

#: Robot queries (mode, record, execute, stop) wait this long, s.
ROBOT_TIMEOUT_S = 30.0

Rep = TypeVar("Rep", bound=BaseModel)


class Requester(Protocol):
    """What the robot client needs of a service: its name and queries."""

    @property
    def name(self) -> str: ...

    def request(
        self, key: str, msg: BaseModel, reply: type[Rep], *, timeout: float = 5.0
    ) -> Rep: ...


class Robot:
    """Mode, record, execute and stop on behalf of ``svc`` (the motions' owner)."""

    def __init__(self, svc: Requester, timeout_s: float = ROBOT_TIMEOUT_S) -> None:
        self.svc = svc
        self.timeout_s = timeout_s

    def _ask(self, key: str, msg: BaseModel, reply: type[Rep]) -> Rep:
        try:
            return self.svc.request(key, msg, reply, timeout=self.timeout_s)
        except RemoteError as exc:
            raise RobotError(f"robot: {exc.reply.message}", exc.reply.code,
                             exc.reply.field) from None  # fmt: skip
        except NoReplyError:
            raise RobotError("the robot does not answer (is robot-sim running?)") from None

    def mode(self, mode: m.RobotMode, speed_scale: float | None = None) -> m.ModeReply:
        kw: dict[str, Any] = {} if speed_scale is None else {"speed_scale": speed_scale}
        return self._ask(keys.ROBOT_MODE, m.ModeRequest(mode=mode, **kw), m.ModeReply)

    def record(self, action: str) -> m.RecordReply:
        req = m.RecordRequest(action=action)
        return self._ask(keys.ROBOT_RECORD, req, m.RecordReply)

    def execute(self, execution_id: str, traj: Trajectory) -> m.ExecuteReply:
        req = m.ExecuteRequest(
            execution_id=execution_id,
            trajectory=m.TrajectoryMsg.from_trajectory(traj),
            mode=m.RobotMode.POSITION,
            owner=self.svc.name,
        )
        return self._ask(keys.ROBOT_EXECUTE, req, m.ExecuteReply)

    def stop(self, reason: str) -> m.StopReply:
        return self._ask(keys.ROBOT_STOP, m.StopRequest(reason=reason), m.StopReply)
