"""The service layer's errors a user can act on; each carries its neutral ``code`` (prefeval.errors)."""

from __future__ import annotations

import re
from typing import ClassVar

from prefeval.errors import ErrorCode, LimitExceeded, PrefevalError

__all__ = [
    "BrokerUnavailable", "Conflict", "ExportError", "Forbidden", "LimitExceeded", "NotFound", "SchemaNotReady",
    "ServiceError", "StoreUnavailable", "StudyFileError", "TrackingUnavailable", "Unavailable", "UnknownMetadataKey",
    "reason",
]


class ServiceError(PrefevalError):
    """Base of the service layer's user-facing errors."""


class Unavailable(ServiceError):
    """A server that cannot be reached. The message says only which one (``service``), so that
    no host, port, user, database or file reaches a caller; ``detail`` says why and where
    (passwords hidden by whoever raises it), for the log."""

    code: ClassVar[ErrorCode] = "unavailable"
    service: ClassVar[str] = "a service"

    def __init__(self, detail: str, *, hint: str | None = None):
        super().__init__(f"the {self.service} is unavailable" + (f"; {hint}" if hint else ""))
        self.detail = detail
        """Why, naming the server (passwords hidden): for the log, never a caller."""


def reason(exc: BaseException) -> str:
    """What a log line says of an error: an ``Unavailable``'s detail, any other's message."""
    return exc.detail if isinstance(exc, Unavailable) else str(exc)


class StoreUnavailable(Unavailable):
    """The database cannot be reached, or its schema is not at head."""

    service = "database"


class SchemaNotReady(StoreUnavailable):
    """A database that ``prefeval db upgrade`` has not brought to head (or a SQLite file not
    made yet): a step for a person to take, not a server to retry, so its code is ``invalid``."""

    code: ClassVar[ErrorCode] = "invalid"

    def __init__(self, detail: str, *, hint: str):
        ServiceError.__init__(self, f"the database is not ready: {hint}")
        self.detail = detail


class BrokerUnavailable(Unavailable):
    """The Celery broker cannot be reached."""

    service = "broker"


class TrackingUnavailable(Unavailable):
    """The MLflow tracking server cannot be reached (results wait in SQL for ``prefeval sync``)."""

    service = "tracking server"


class NotFound(ServiceError):
    """A study, batch or job that does not exist (or that the caller may not see)."""

    code: ClassVar[ErrorCode] = "not_found"


class Forbidden(ServiceError):
    """The caller's token does not allow this; the message never names another study."""

    code: ClassVar[ErrorCode] = "forbidden"


class Conflict(ServiceError):
    """The request contradicts what is stored (a study name taken by another definition)."""

    code: ClassVar[ErrorCode] = "conflict"


class UnknownMetadataKey(ServiceError):
    """A metadata key that no participant of the study has (a typo would answer nothing)."""


class StudyFileError(ServiceError):
    """A study file that cannot be used."""


class ExportError(ServiceError):
    """A study export that cannot be written, or a folder (or archive) that cannot be imported:
    the message names the file and line (service.portable), or the member (service.portable_zip)."""

    @property
    def source(self) -> str | None:
        """The file, and line, the message starts with (``evaluations.jsonl line 3``), or None."""
        found = _EXPORT_FILE.match(str(self))
        return found[0] if found else None


_EXPORT_FILE = re.compile(r"[a-z_]+\.jsonl?(?: line \d+)?(?=:| )")
