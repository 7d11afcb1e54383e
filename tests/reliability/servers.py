"""Servers a fault test owns, so that breaking them never touches the shared ones.

``RedisServer`` and ``MlflowServer`` are real server processes on free ports, each in a
process group of its own (tests/harness.py ``Process``); ``TcpProxy`` is a thread in the test process forwarding a local
port to PostgreSQL, which can refuse connections, cut the open ones, or cut one transaction
at a chosen statement.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import socket
import sys
import threading
import urllib.request
from collections.abc import Callable
from pathlib import Path

from tests.harness import Process, free_port, wait_for

VENV_BIN = Path(sys.executable).parent


class RedisServer(Process):
    """``redis-server`` on a port of its own, with no persistence: a restart loses every message."""

    def __init__(self, folder: Path, port: int | None = None):
        super().__init__(log=folder / "redis.log")
        self.folder = folder
        self.port = port or free_port()
        self.url = f"redis://127.0.0.1:{self.port}/0"

    def start(self) -> RedisServer:
        binary = shutil.which("redis-server")
        assert binary, "redis-server is not installed"
        self.spawn([
            binary, "--port", str(self.port), "--bind", "127.0.0.1", "--save", "", "--appendonly", "no",
            "--daemonize", "no", "--dir", str(self.folder),
        ])
        wait_for(self._pings, timeout=20, what=f"redis-server on port {self.port}", describe=self.tail)
        return self

    def client(self):
        import redis

        return redis.Redis(host="127.0.0.1", port=self.port, socket_connect_timeout=2, socket_timeout=5)

    def _pings(self) -> bool:
        try:
            client = self.client()
            try:
                return bool(client.ping())
            finally:
                client.close()
        except Exception:
            return False


class MlflowServer(Process):
    """``mlflow server`` on a port of its own: SQLite backend store, artifacts served from a folder."""

    def __init__(self, folder: Path, port: int | None = None):
        super().__init__(log=folder / "mlflow-server.log", env=_mlflow_environment())
        self.folder = folder
        self.port = port or free_port()
        self.url = f"http://127.0.0.1:{self.port}"

    def start(self, timeout: float = 60, wait: bool = True) -> MlflowServer:
        self.spawn([
            str(VENV_BIN / "mlflow"), "server", "--host", "127.0.0.1", "--port", str(self.port), "--workers", "1",
            "--backend-store-uri", f"sqlite:///{self.folder / 'mlflow.db'}",
            "--artifacts-destination", str(self.folder / "artifacts"),
        ])
        if wait:
            self.wait_healthy(timeout)
        return self

    def wait_healthy(self, timeout: float = 60) -> None:
        wait_for(self.healthy, timeout=timeout, what=f"mlflow server on port {self.port}", describe=self.tail)

    def healthy(self) -> bool:
        if self.process is None or self.process.poll() is not None:
            return False
        try:
            with urllib.request.urlopen(f"{self.url}/health", timeout=2) as response:
                return response.status == 200
        except Exception:
            return False

    def client(self):
        os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")
        from mlflow import MlflowClient

        return MlflowClient(tracking_uri=self.url)

    def evaluation_runs(self, experiment: str) -> list:
        """The experiment's runs of participant evaluations (tagged with their evaluation id)."""
        client = self.client()
        found = client.get_experiment_by_name(experiment)
        if found is None:
            return []
        runs = client.search_runs([found.experiment_id], max_results=5000)
        return [r for r in runs if "prefeval.evaluation_id" in r.data.tags]


def _mlflow_environment() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("MLFLOW_")}
    # No job runner (huey consumers) and no telemetry: a bare tracking server starts in seconds.
    env.update(MLFLOW_SERVER_ENABLE_JOB_EXECUTION="false", MLFLOW_DISABLE_TELEMETRY="true")
    return env


class TcpProxy:
    """Forwards ``host``:``port`` (127.0.0.1 unless named) to ``target``, from a thread of the test process.

    ``stop()`` closes the listening socket (new connections are refused) and cuts every open
    connection. ``start()`` may arm one fault on the client-to-server stream:

    - ``cut_before=b"..."``: the first message holding these bytes is dropped and every
      connection cut (a transaction cut in the middle); ``cut_before=(b"...", n)``: the n-th;
    - ``lose_reply=(b"arm", b"..."): on a connection that sent ``arm``, the first message
      holding the second bytes is forwarded, the server's replies are dropped, and every
      connection is cut once the server has had time to act on it (a COMMIT whose answer is lost).

    Either leaves the proxy stopped, with ``tripped`` set. ``call_before=(arm, trigger, fn)``:
    on a connection that sent ``arm``, ``fn()`` is called once before the first message holding
    ``trigger`` is forwarded (a partition made at that moment: the proxy keeps forwarding).
    """

    def __init__(self, target: tuple[str, int], port: int | None = None, host: str = "127.0.0.1"):
        self.target, self.host = target, host
        self.port = port or free_port()
        self.tripped = threading.Event()
        self._lock = threading.Lock()
        self._sockets: set[socket.socket] = set()
        self._stopping = threading.Event()
        self._thread: threading.Thread | None = None
        self._cut_before: bytes | None = None
        self._cut_after_seen = 0
        self._seen = 0
        self._lose_reply: tuple[bytes, bytes] | None = None
        self._call_before: tuple[bytes, bytes, Callable[[], None]] | None = None

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def start(
        self, *, cut_before: bytes | tuple[bytes, int] | None = None, lose_reply: tuple[bytes, bytes] | None = None,
        call_before: tuple[bytes, bytes, Callable[[], None]] | None = None,
    ) -> TcpProxy:
        assert not self.running
        if isinstance(cut_before, bytes):
            cut_before = (cut_before, 1)
        self._cut_before, self._cut_after_seen = cut_before if cut_before else (None, 0)
        self._seen = 0
        self._lose_reply = lose_reply
        self._call_before = call_before
        self.tripped.clear()
        self._stopping.clear()
        listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        listener.bind((self.host, self.port))
        listener.listen(64)
        listener.settimeout(0.1)
        self._thread = threading.Thread(target=self._serve, args=(listener,), name=f"proxy-{self.port}", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stopping.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=5)
        with self._lock:
            sockets, self._sockets = list(self._sockets), set()
        for s in sockets:
            _close(s)

    def _serve(self, listener: socket.socket) -> None:
        try:
            while not self._stopping.is_set():
                try:
                    client, _ = listener.accept()
                except TimeoutError:
                    continue
                except OSError:
                    break
                client.settimeout(None)
                try:
                    server = socket.create_connection(self.target, timeout=5)
                    server.settimeout(None)
                except OSError:
                    _close(client)
                    continue
                with self._lock:
                    self._sockets.update((client, server))
                state = {"armed": False, "deaf": False}
                threading.Thread(target=self._pump, args=(client, server, True, state), daemon=True).start()
                threading.Thread(target=self._pump, args=(server, client, False, state), daemon=True).start()
        finally:
            listener.close()  # from here connections are refused

    def _pump(self, source: socket.socket, sink: socket.socket, upstream: bool, state: dict) -> None:
        while True:
            try:
                data = source.recv(65536)
            except OSError:
                break
            if not data:
                break
            if upstream and self._cut_before and self._cut_before in data and not self.tripped.is_set():
                with self._lock:
                    self._seen += 1
                    due = self._seen >= self._cut_after_seen
                if due:
                    self.tripped.set()
                    self.stop()
                    break
            if upstream and self._lose_reply and not self.tripped.is_set():
                arm, trigger = self._lose_reply
                if arm in data:
                    state["armed"] = True
                elif state["armed"] and trigger in data:
                    self.tripped.set()
                    state["deaf"] = True
                    with contextlib.suppress(OSError):
                        sink.sendall(data)
                    threading.Timer(0.5, self.stop).start()  # the server acts; its answer never arrives
                    continue
            if upstream and self._call_before and not self.tripped.is_set():
                arm, trigger, call = self._call_before
                state["seen_arm"] = state.get("seen_arm") or arm in data
                if state["seen_arm"] and trigger in data:
                    with self._lock:
                        first = not self.tripped.is_set()
                        self.tripped.set()
                    if first:
                        call()
            if not upstream and state["deaf"]:
                continue
            try:
                sink.sendall(data)
            except OSError:
                break
        with self._lock:
            self._sockets.difference_update((source, sink))
        _close(source)
        _close(sink)


def _close(s: socket.socket) -> None:
    with contextlib.suppress(OSError):
        s.shutdown(socket.SHUT_RDWR)
    with contextlib.suppress(OSError):
        s.close()
