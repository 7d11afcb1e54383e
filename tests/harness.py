"""Real processes for the end-to-end tests, the fault tests and the pipeline benchmarks.

One place starts ``prefeval worker`` (and any other server) processes, waits on them and
stops them: each runs in a process group of its own, so that stopping or killing it reaches
its pool processes too and never anything else. Plain Python (no pytest): the benchmarks
import it as ``tests.harness`` (bench/_common.py puts the repository root on sys.path).
"""

from __future__ import annotations

import contextlib
import os
import re
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, TypeVar

ROOT = Path(__file__).resolve().parents[1]
T = TypeVar("T")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def command_environment(settings_env: Mapping[str, Any]) -> dict[str, str]:
    """This process's environment without any PREFEVAL_* / MLFLOW_* of the caller, plus
    ``settings_env``; the repository importable and MLflow's telemetry off."""
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PREFEVAL_", "MLFLOW_"))}
    env.update({k: str(v) for k, v in settings_env.items()})
    env.update(PYTHONPATH=str(ROOT), MLFLOW_DISABLE_TELEMETRY="true")
    return env


def wait_for(condition: Callable[[], T], *, timeout: float, what: str,
             describe: Callable[[], str] = lambda: "", interval: float = 0.25) -> T:
    """The first true value of ``condition()``; after ``timeout`` seconds an AssertionError
    naming ``what``, with ``describe()`` (logs, job states) to show why."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(interval)
    raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}\n{describe()}")


def _children(pid: int) -> list[int]:
    try:
        return [int(p) for p in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]
    except OSError:
        return []


def process_cpu_seconds(pid: int) -> float:
    """utime + stime of a live process, from /proc (0 when it is gone)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def run_queue_wait_seconds(pid: int) -> float:
    """Seconds the threads of a live process waited for a CPU while runnable (/proc schedstat)."""
    total = 0
    try:
        tasks = list(Path(f"/proc/{pid}/task").iterdir())
    except OSError:
        return 0.0
    for task in tasks:
        try:
            total += int((task / "schedstat").read_text().split()[1])
        except (OSError, IndexError, ValueError):
            continue
    return total / 1e9


class Process:
    """A command in a process group of its own, its output appended to ``log``."""

    def __init__(self, *, log: Path, env: Mapping[str, str] | None = None, cwd: Path | None = None) -> None:
        self.log, self.env, self.cwd = Path(log), env, cwd
        self.process: subprocess.Popen | None = None

    def spawn(self, argv: list[str]) -> None:
        assert not self.running, f"{argv[0]} is already running"
        with self.log.open("ab") as out:
            self.process = subprocess.Popen(
                argv, env=None if self.env is None else dict(self.env), cwd=self.cwd, stdout=out,
                stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, start_new_session=True,
            )

    @property
    def pid(self) -> int:
        assert self.process is not None, "not started"
        return self.process.pid

    @property
    def running(self) -> bool:
        return self.process is not None and self.process.poll() is None

    def poll(self) -> int | None:
        assert self.process is not None, "not started"
        return self.process.poll()

    def wait(self, timeout: float | None = None) -> int:
        assert self.process is not None, "not started"
        return self.process.wait(timeout)

    def text(self) -> str:
        try:
            return self.log.read_text(errors="replace")
        except OSError:
            return ""

    def tail(self, lines: int = 30) -> str:
        return "\n".join(self.text().splitlines()[-lines:])

    def signal(self, sig: int) -> None:
        """``sig`` to the whole group (SIGSTOP / SIGCONT freeze and thaw it whole)."""
        if self.running:
            os.killpg(self.pid, sig)

    def kill(self) -> None:
        """SIGKILL to the whole group: no shutdown of any kind."""
        if self.process is None:
            return
        self._kill_group()
        self.process.wait(timeout=30)

    def stop(self, timeout: float = 30.0) -> int | None:
        """SIGTERM (a graceful shutdown), SIGKILL after ``timeout``; then SIGKILL to what is
        left of the group (pool processes of a worker that was killed outright)."""
        if self.process is None:
            return None
        if self.process.poll() is None:
            os.killpg(self.pid, signal.SIGTERM)
            try:
                self.process.wait(timeout)
            except subprocess.TimeoutExpired:
                self._kill_group()
                self.process.wait(10)
        self._kill_group()
        return self.process.returncode

    def _kill_group(self) -> None:
        with contextlib.suppress(ProcessLookupError, PermissionError):  # the group is gone already
            os.killpg(self.pid, signal.SIGKILL)

    def cpu_seconds(self) -> float:
        """User + system CPU of the process and its children so far (live processes only)."""
        if not self.running:
            return 0.0
        return sum(process_cpu_seconds(pid) for pid in [self.pid, *_children(self.pid)])

    def run_queue_wait_seconds(self) -> float:
        if not self.running:
            return 0.0
        return sum(run_queue_wait_seconds(pid) for pid in [self.pid, *_children(self.pid)])

    def wait_logged(self, marker: str, timeout: float) -> float:
        """Seconds until ``marker`` is in the log; raises if the process exited or took too long."""
        begin = time.monotonic()

        def logged() -> bool:
            if marker in self.text():
                return True
            if self.poll() is not None:
                raise RuntimeError(f"process {self.pid} exited with {self.poll()}:\n{self.tail()}")
            return False

        wait_for(logged, timeout=timeout, what=f"{marker!r} from process {self.pid}", describe=self.tail, interval=0.1)
        return time.monotonic() - begin


class Worker(Process):
    """One ``prefeval worker --concurrency N`` process, run through ``prefix`` (``ip netns exec NS``) if given."""

    def __init__(
        self, *, env: Mapping[str, str], cwd: Path, log: Path, concurrency: int = 1, prefix: Sequence[str] = ()
    ) -> None:
        super().__init__(log=log, env=env, cwd=cwd)
        self.concurrency, self.prefix = concurrency, list(prefix)

    def start(self) -> Worker:
        self.spawn([
            *self.prefix, sys.executable, "-m", "cli.main", "worker",
            "--concurrency", str(self.concurrency), "--loglevel", "INFO",
        ])
        return self

    @property
    def hostname(self) -> str:
        """The Celery node name ``run_worker`` gives it."""
        return f"prefeval-{self.pid}@{socket.gethostname()}"

    def wait_ready(self, timeout: float = 90) -> float:
        """Seconds until the worker logged 'ready.'; raises if it exited or took too long."""
        return self.wait_logged(" ready.", timeout)

    def problems(self) -> list[str]:
        """Log lines at WARNING or above, and tracebacks."""
        return [
            line.strip() for line in self.text().splitlines()
            if re.search(r"(WARNING|ERROR|CRITICAL)/", line) or line.startswith("Traceback")
        ]


class ApiServer(Process):
    """One ``prefeval serve`` process on a free port of this machine."""

    def __init__(self, *, env: Mapping[str, str], cwd: Path, log: Path, command: Sequence[str] | None = None) -> None:
        """``command``: what serves instead of ``prefeval serve`` (its argv; ``--port`` is added)."""
        super().__init__(log=log, env=env, cwd=cwd)
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.command = list(command) if command else [sys.executable, "-m", "cli.main", "serve"]

    def start(self, timeout: float = 60) -> ApiServer:
        import urllib.error
        import urllib.request

        self.spawn([*self.command, "--port", str(self.port)])

        def answers() -> bool:
            assert self.running, f"prefeval serve exited:\n{self.tail()}"
            try:
                with urllib.request.urlopen(f"{self.url}/health", timeout=2):
                    return True
            except urllib.error.HTTPError:
                return True  # degraded is an answer
            except OSError:
                return False

        wait_for(answers, timeout=timeout, what="prefeval serve to answer", describe=self.tail, interval=0.1)
        return self


def _poll(url: str, interval: float, ready, stop, out) -> None:
    import httpx

    latencies = []
    with httpx.Client(timeout=60) as client:
        client.get(url)
        ready.set()
        while not stop.is_set():
            started = time.perf_counter()
            client.get(url)
            latencies.append(time.perf_counter() - started)
            time.sleep(interval)
    out.put(latencies)


def latencies_while(
    url: str, work: Callable[[], T], *, interval: float = 0.01, settle: float = 0.2
) -> tuple[T, list[float]]:
    """``work()``'s result, and the latency of each GET of ``url`` that another process made
    meanwhile (every ``interval`` seconds, from ``settle`` seconds before to after): what any
    caller of the server saw while ``work`` ran, with no share of this process's interpreter."""
    import multiprocessing

    spawn = multiprocessing.get_context("spawn")  # no fork of a process with threads
    ready, stop, out = spawn.Event(), spawn.Event(), spawn.Queue()
    poller = spawn.Process(target=_poll, args=(url, interval, ready, stop, out))
    poller.start()
    try:
        assert ready.wait(60), "the poller never reached the server"
        time.sleep(settle)
        result = work()
        time.sleep(settle)
    finally:
        stop.set()
    latencies = out.get(timeout=60)
    poller.join(30)
    return result, sorted(latencies)


def quantile(sorted_values: Sequence[float], q: float) -> float:
    """The ``q`` quantile of already sorted values (the nearest rank below)."""
    return sorted_values[int(q * (len(sorted_values) - 1))]
