"""Errors a user can act on; the command line prints each as one line (the API maps them to codes)."""

from __future__ import annotations


class ServiceError(Exception):
    """Base of the service layer's user-facing errors."""


class StoreUnavailable(ServiceError):
    """The database cannot be reached, or its schema is not at head."""


class BrokerUnavailable(ServiceError):
    """The Celery broker cannot be reached."""


class NotFound(ServiceError):
    """A study, batch or job that does not exist."""


class Conflict(ServiceError):
    """The request contradicts what is stored (a study name taken by another definition)."""


class StudyFileError(ServiceError):
    """A study file that cannot be used."""


class LimitExceeded(ServiceError):
    """A request over one of the settings' input limits (named in the message)."""
