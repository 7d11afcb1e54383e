"""Running a Celery worker: one torch thread per pool process, the periodic lease sweep, and a
lower CPU priority than the API's (``PREFEVAL_WORKER_NICE``)."""

from __future__ import annotations

import logging
import os
import socket
import threading

from celery import signals

from service.dispatch import requeue_lost
from service.queue import app, check_broker, configure
from service.settings import Settings
from service.store.db import database

log = logging.getLogger("prefeval.worker")


class Sweep:
    """Publishes again, every ``sweep_seconds``, the jobs whose lease ran out or whose message was lost."""

    def __init__(self, settings: Settings):
        self.settings = settings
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
                count = requeue_lost(database(self.settings), settings=self.settings)
                if count:
                    log.info("published %d job(s) again", count)
            except Exception as exc:  # the next sweep tries again
                log.warning("lease sweep failed: %s", exc)


def _pin_threads(settings: Settings) -> None:
    # torch at the worker's start: importing this module (lower_priority, the sweep) stays light.
    import torch

    from prefeval.irl import set_auto_device

    torch.set_num_threads(settings.torch_threads)
    set_auto_device(settings.device)  # PREFEVAL_DEVICE: refused here, at start, when there is no GPU


def lower_priority(nice: int) -> int:
    """Run this process (and the pool processes it forks) at ``nice``, or lower where it already
    is (raising a priority needs privileges); returns the niceness it runs at."""
    if nice > os.getpriority(os.PRIO_PROCESS, 0):
        os.setpriority(os.PRIO_PROCESS, 0, nice)
    return os.getpriority(os.PRIO_PROCESS, 0)


def run_worker(settings: Settings, *, concurrency: int, loglevel: str = "INFO") -> None:
    """Start a worker on the settings' queue (blocks until it is stopped)."""
    nice = lower_priority(settings.worker_nice)
    log.info("worker at niceness %d (PREFEVAL_WORKER_NICE)", nice)
    configure(settings)
    check_broker(settings)
    database(settings).check_schema()
    sweep = Sweep(settings)

    @signals.worker_process_init.connect(weak=False)
    def _child_started(**_kwargs) -> None:
        # A forked pool process must not share the parent's pooled connections.
        database(settings).engine.dispose(close=False)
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
