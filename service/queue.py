"""The Celery app, its configuration and the broker checks (no SQL here: service.dispatch
publishes jobs and marks them).

The service publishes by task name; ``workers.tasks`` registers the task on this app, which
names it in ``include`` (by name: service/ never imports workers/ in code). A worker imports
it on start; with no broker configured (the embedded mode) ``embedded_task`` imports it on
first use and runs the same task in this process with ``Task.apply``: one code path, no server.
"""

from __future__ import annotations

from typing import Any

from celery import Celery
from kombu.exceptions import ChannelError

from service.errors import BrokerUnavailable
from service.settings import Settings, hide_passwords

EVALUATE_TASK = "prefeval.evaluate_jobs"
"""Learn and score a chunk of jobs of one study: args [job_ids, fill] (fill: take other queued
jobs of the study too, up to the chunk size)."""

TASK_MODULES = ["workers.tasks"]
"""Modules that register tasks on the app (imported by the worker and by the embedded mode)."""

app = Celery("prefeval", include=TASK_MODULES)


def celery_configuration(settings: Settings) -> dict[str, Any]:
    """Celery's own configuration for the settings: the broker and the reliability options of
    docs/design.md. Only this goes into ``app.conf``; prefeval's settings travel in the caller's
    context (service.context), never on the app."""
    return dict(
        broker_url=settings.broker_url or "memory://",
        result_backend=None,  # results live in SQL
        task_ignore_result=True,
        task_serializer="json",
        accept_content=["json"],
        task_acks_late=True,  # a message is acked only once its task has returned
        task_reject_on_worker_lost=True,  # a killed pool process puts its message back
        worker_prefetch_multiplier=1,
        task_default_queue=settings.queue,
        broker_connection_retry_on_startup=True,
        broker_connection_timeout=settings.broker_timeout_seconds,  # a submit waits this long at most
        # Unacked messages come back after this long (a worker killed outright); the lease
        # sweep usually gets there first.
        broker_transport_options={
            "visibility_timeout": max(60, int(2 * settings.lease_seconds)),
            # How long a publish retries its connection. Here, not only in the connection's
            # timeout: kombu keys its process-wide pools by URL and these options alone.
            "connect_retries_timeout": settings.broker_timeout_seconds,
            # kombu's first pause (2 s) would outlast a short timeout: retry sooner.
            "interval_start": 0.1, "interval_step": 0.5, "interval_max": 1.0,
        },
        worker_hijack_root_logger=False,
    )


def configure(settings: Settings) -> Celery:
    """Point the app at the settings' broker, with the reliability options of docs/design.md."""
    wanted = celery_configuration(settings)
    if all(app.conf.get(key) == value for key, value in wanted.items()):
        return app  # already so: every publish asks
    pooled = ("broker_url", "broker_connection_timeout", "broker_transport_options")
    if app.conf.get("broker_url") is not None and any(app.conf.get(k) != wanted[k] for k in pooled):
        # The connection and producer pools keep the connections' options they were made
        # with; Celery offers no public reset of the producer pool, so drop it (it is made
        # again on first use).
        app.close()
        app.amqp._producer_pool = None
    app.conf.update(**wanted)
    return app


def embedded_task():
    """The evaluation task, its module imported from the app's ``include`` if nobody did yet."""
    task = app.tasks.get(EVALUATE_TASK)
    if task is None:
        app.loader.import_default_modules()
        task = app.tasks.get(EVALUATE_TASK)
    if task is None:
        raise RuntimeError(f"none of {TASK_MODULES} registers {EVALUATE_TASK!r}")
    return task


def broker_queue_length(settings: Settings) -> int | None:
    """Messages waiting in the broker's queue (None when it cannot be told)."""
    if settings.embedded:
        return 0
    configure(settings)
    try:
        with app.connection_for_read() as connection, connection.channel() as channel:
            try:
                return channel.queue_declare(queue=settings.queue, passive=True).message_count
            except ChannelError:
                return 0  # Redis keeps no empty list: an undeclared queue holds nothing
    except Exception:
        return None


def check_broker(settings: Settings) -> None:
    if settings.embedded:
        return
    configure(settings)
    try:
        with app.connection_for_read() as connection:
            connection.ensure_connection(max_retries=1, timeout=5)
    except Exception as exc:
        raise BrokerUnavailable(hide_passwords(f"cannot reach the broker {settings.broker_url}: {exc}")) from None
