"""The learning service's domain errors: each says which error code its refusal gets.

Handlers never match on message text: :func:`request_error` maps a :class:`DomainError`
(store, state table, robot, workflow) or a :class:`~services.learning.logic.LearningError`
(the data cannot be learned from) to the :class:`RequestError` the runtime answers with.
"""

from __future__ import annotations

from typing import ClassVar

from lap_common.bus.messages import ErrorCode
from lap_common.bus.runtime import RequestError
from services.learning.logic import LearningError


class DomainError(Exception):
    """A command that cannot be done; ``code`` and ``field`` go into the error reply."""

    code: ClassVar[ErrorCode] = ErrorCode.INVALID_REQUEST
    field: ClassVar[str | None] = None


class NoSkillError(DomainError):
    """No skill named, and none active yet."""

    field = "skill"


class SkillBusyError(DomainError):
    """The skill is being run (delete, import over it)."""

    code = ErrorCode.BUSY
    field = "skill"


class RobotError(DomainError):
    """The robot refused or did not answer; ``code`` is the robot's (e.g. ``busy``)."""

    def __init__(self, message: str, code: ErrorCode = ErrorCode.INVALID_REQUEST,
                 field: str | None = None) -> None:  # fmt: skip
        super().__init__(message)
        self.code = code  # type: ignore[misc]
        self.field = field  # type: ignore[misc]


class ProduceError(DomainError):
    """The executor refused a production run or did not answer."""


def request_error(exc: DomainError | LearningError, field: str | None = None) -> RequestError:
    """The error reply for a domain error (``field``: the request's data field, for a
    :class:`LearningError`)."""
    if isinstance(exc, LearningError):
        return RequestError(str(exc), code=ErrorCode.INVALID_REQUEST, field=field)
    return RequestError(str(exc), code=exc.code, field=exc.field)


class NotAcceptedError(DomainError):
    """Publishing a version that is not accepted."""

    field = "version"


class LibraryError(DomainError):
    """The library refused, did not answer, or sent what its provenance does not say;
    ``code`` is the library's (e.g. ``not_found``)."""

    def __init__(self, message: str, code: ErrorCode = ErrorCode.INVALID_REQUEST,
                 field: str | None = None) -> None:  # fmt: skip
        super().__init__(message)
        self.code = code  # type: ignore[misc]
        self.field = field  # type: ignore[misc]
