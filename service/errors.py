"""The service layer's errors a user can act on; each carries its neutral ``code`` (prefeval.errors)."""

from __future__ import annotations

from typing import ClassVar

from prefeval.errors import ErrorCode, LimitExceeded, PrefevalError

__all__ = [
    "BrokerUnavailable", "Conflict", "Forbidden", "LimitExceeded", "NotFound", "ServiceError",
    "StoreUnavailable", "StudyFileError", "TrackingUnavailable",
]


class ServiceError(PrefevalError):
    """Base of the service layer's user-facing errors."""


class StoreUnavailable(ServiceError):
    """The database cannot be reached, or its schema is not at head."""

    code: ClassVar[ErrorCode] = "unavailable"


class BrokerUnavailable(ServiceError):
    """The Celery broker cannot be reached."""

    code: ClassVar[ErrorCode] = "unavailable"


class TrackingUnavailable(ServiceError):
    """The MLflow tracking server cannot be reached (results wait in SQL for ``prefeval sync``)."""

    code: ClassVar[ErrorCode] = "unavailable"


class NotFound(ServiceError):
    """A study, batch or job that does not exist (or that the caller may not see)."""

    code: ClassVar[ErrorCode] = "not_found"


class Forbidden(ServiceError):
    """The caller's token does not allow this; the message never names another study."""

    code: ClassVar[ErrorCode] = "forbidden"


class Conflict(ServiceError):
    """The request contradicts what is stored (a study name taken by another definition)."""

    code: ClassVar[ErrorCode] = "conflict"


class StudyFileError(ServiceError):
    """A study file that cannot be used."""
