"""Running a Celery worker: one torch thread per pool process, the periodic lease sweep, and a
lower CPU priority than the API's (``PREFEVAL_WORKER_NICE``).

``run_worker`` is the worker's entry point: it builds the worker's context from the environment
it starts with (``workers.tasks.worker_context``), and every pool process, forked from it,
runs its tasks on that context.
"""

from __future__ import annotations

import logging
import os
import socket
import threading

from celery import signals

from service.context import Context
from service.dispatch import requeue_lost
from service.errors import BrokerUnavailable, reason
from service.participation import mark_abandoned
from service.queue import check_broker
from service.settings import Settings
from workers.tasks import worker_context

log = logging.getLogger("prefeval.worker")


class Sweep:
    """Publishes again, every ``sweep_seconds``, the jobs whose lease ran out or whose message was
    lost, and flags the study app's sessions that expired unfinished (``mark_abandoned``)."""

    def __init__(self, context: Context):
        self.context, self.settings = context, context.settings
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="prefeval-sweep", daemon=True)

    def start(self) -> None:
        if self.settings.sweep_seconds > 0:
            self._thread.start()

    def stop(self) -> None:
        self._stop.set()

    def _run(self) -> None:
        while not self._stop.wait(self.settings.sweep_seconds):
            try:
                count = requeue_lost(self.context)
                if count:
                    log.info("published %d job(s) again", count)
                if abandoned := mark_abandoned(self.context.database):
                    log.info("%d study-app session(s) expired unfinished: marked abandoned", abandoned)
            except Exception as exc:  # the next sweep tries again
                log.warning("lease sweep failed: %s", reason(exc))


def _pin_threads(settings: Settings) -> None:
    # torch at the worker's start: importing this module (lower_priority, the sweep) stays light.
    import torch

    from prefeval.irl import resolve_device

    torch.set_num_threads(settings.torch_threads)
    resolve_device(settings.device, where="PREFEVAL_DEVICE")  # refused here, at start, when there is no GPU


def lower_priority(nice: int) -> int:
    """Run this process (and the pool processes it forks) at ``nice``, or lower where it already
    is (raising a priority needs privileges); returns the niceness it runs at."""
    if nice > os.getpriority(os.PRIO_PROCESS, 0):
        os.setpriority(os.PRIO_PROCESS, 0, nice)
    return os.getpriority(os.PRIO_PROCESS, 0)


def run_worker(*, concurrency: int, loglevel: str = "INFO") -> None:
    """Start a worker on the queue of the environment's settings (blocks until it is stopped)."""
    context = worker_context()
    settings = context.settings
    if settings.embedded:
        raise BrokerUnavailable(
            "no broker is configured",
            hint="no broker is configured (PREFEVAL_BROKER_URL); in the embedded mode 'submit' runs the jobs itself",
        )
    nice = lower_priority(settings.worker_nice)
    log.info("worker at niceness %d (PREFEVAL_WORKER_NICE)", nice)
    app = context.queue
    check_broker(settings)
    context.database.check_schema()
    sweep = Sweep(context)

    @signals.worker_process_init.connect(weak=False)
    def _child_started(**_kwargs) -> None:
        # A forked pool process must not share the parent's pooled connections.
        context.database.engine.dispose(close=False)
        _pin_threads(settings)

    @signals.worker_ready.connect(weak=False)
    def _ready(**_kwargs) -> None:
        sweep.start()

    @signals.worker_shutdown.connect(weak=False)
    def _shutdown(**_kwargs) -> None:
        sweep.stop()

    app.worker_main(
        [
            "worker",
            f"--concurrency={concurrency}",
            f"--queues={settings.queue}",
            f"--loglevel={loglevel}",
            "--pool=prefork",
            f"--hostname=prefeval-{os.getpid()}@{socket.gethostname()}",
            "--without-gossip",
            "--without-mingle",
        ]
    )
