"""The service layer's errors a user can act on; each carries its exit code and HTTP status."""

from __future__ import annotations

from typing import ClassVar

from prefeval.errors import LimitExceeded, PrefevalError

__all__ = [
    "BrokerUnavailable", "Conflict", "Forbidden", "LimitExceeded", "NotFound", "ServiceError",
    "StoreUnavailable", "StudyFileError", "TrackingUnavailable",
]


class ServiceError(PrefevalError):
    """Base of the service layer's user-facing errors."""


class StoreUnavailable(ServiceError):
    """The database cannot be reached, or its schema is not at head."""

    exit_code: ClassVar[int] = 3
    http_status: ClassVar[int] = 503


class BrokerUnavailable(ServiceError):
    """The Celery broker cannot be reached."""

    exit_code: ClassVar[int] = 3
    http_status: ClassVar[int] = 503


class TrackingUnavailable(ServiceError):
    """The MLflow tracking server cannot be reached (results wait in SQL for ``prefeval sync``)."""

    exit_code: ClassVar[int] = 3
    http_status: ClassVar[int] = 503


class NotFound(ServiceError):
    """A study, batch or job that does not exist (or that the caller may not see)."""

    http_status: ClassVar[int] = 404


class Forbidden(ServiceError):
    """The caller's token does not allow this; the message never names another study."""

    http_status: ClassVar[int] = 403


class Conflict(ServiceError):
    """The request contradicts what is stored (a study name taken by another definition)."""

    http_status: ClassVar[int] = 409


class StudyFileError(ServiceError):
    """A study file that cannot be used."""
