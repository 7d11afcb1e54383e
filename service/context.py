"""The context an entry point runs on: its settings, database, queue and tracker, built once.

Each entry point builds one and hands it down: the command line one per command
(``cli.pipeline``), the API's app factory one per app (``app.state.context``), and a worker one
at start, from the environment it starts with, which its pool processes inherit
(``workers.tasks.worker_context``). Nothing below them keeps prefeval's settings in a global;
the embedded mode hands its caller's context to the task it runs in-process
(``service.dispatch``). Two contexts in one process (two databases, two studies' tests)
therefore never see each other's settings.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING

from service.settings import Settings
from service.store.db import Database, database

if TYPE_CHECKING:
    from celery import Celery

    from service.tracking import Tracker


@dataclass(frozen=True)
class Context:
    """Settings and what is made from them; ``queue`` and ``tracker`` load Celery and MLflow
    only when used, so that a reading command starts without them."""

    settings: Settings
    database: Database
    """The settings' database: ``service.store.db.database`` by default (one engine per settings)."""

    @classmethod
    def of(cls, settings: Settings) -> Context:
        return cls(settings=settings, database=database(settings))

    @classmethod
    def from_env(cls, environ: Mapping[str, str] | None = None, *, cwd: str | Path | None = None) -> Context:
        """The context of ``environ`` (default ``os.environ``): for an entry point to call, once."""
        return cls.of(Settings.from_env(environ, cwd=cwd))

    @property
    def queue(self) -> Celery:
        """The Celery app, pointed at these settings' broker. One app per process holds the tasks,
        so each use points it again (nothing to do when it is there already)."""
        from service.queue import configure  # Celery loads when something is published, not before

        return configure(self.settings)

    @cached_property
    def tracker(self) -> Tracker:
        """The MLflow tracker of the settings' tracking URI, opened on first use (MLflow is heavy)."""
        from service.tracking import Tracker  # lazy: MLflow loads only where something is logged

        return Tracker(tracking_uri=self.settings.tracking_uri, timeout_seconds=self.settings.tracking_timeout_seconds)
