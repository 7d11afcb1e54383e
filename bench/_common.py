"""Shared helpers of the benchmark scripts: tables, a tee into bench/results/, peak-memory
sampling, and trajectory sampling from a TabularMDP.

Nothing here writes outside bench/results/.
"""

from __future__ import annotations

import os
import platform
import sys
import threading
import time
from collections.abc import Sequence
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import torch

BENCH_DIR = Path(__file__).resolve().parent
RESULTS_DIR = BENCH_DIR / "results"
REPO_ROOT = BENCH_DIR.parent
if str(REPO_ROOT) not in sys.path:  # run as `python bench/x.py` without installing prefeval
    sys.path.insert(0, str(REPO_ROOT))

from prefeval.demonstrations import DemonstrationSet, Trajectory  # noqa: E402
from prefeval.mdp import TabularMDP  # noqa: E402


# -- output --------------------------------------------------------------------------------------
class Tee:
    """Print to stdout and keep every line, to save the whole output at the end."""

    def __init__(self) -> None:
        self.lines: list[str] = []

    def __call__(self, text: str = "") -> None:
        print(text, flush=True)
        self.lines.append(text)

    def save(self, path: Path | None) -> None:
        if path is None:
            return
        path = Path(path).resolve()
        if RESULTS_DIR not in path.parents:
            raise SystemExit(f"refusing to write {path}: results go under {RESULTS_DIR}")
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text("\n".join(self.lines) + "\n")
        print(f"(saved to {path.relative_to(REPO_ROOT)})", flush=True)


def results_path(name: str, quick: bool, out: str | None, no_save: bool) -> Path | None:
    if no_save:
        return None
    if out:
        p = Path(out)
        return p if p.is_absolute() else (Path.cwd() / p)
    return RESULTS_DIR / f"{name}{'-quick' if quick else ''}.txt"


def table(headers: Sequence[str], rows: Sequence[Sequence[object]], align: str | None = None) -> str:
    """A plain-text table with aligned columns; ``align`` is one of l/r per column."""
    cells = [[str(h) for h in headers]] + [[str(c) for c in row] for row in rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(headers))]
    align = align or ("l" + "r" * (len(headers) - 1))

    def fmt(row):
        return "  ".join(c.ljust(w) if a == "l" else c.rjust(w) for c, w, a in zip(row, widths, align)).rstrip()

    rule = "  ".join("-" * w for w in widths)
    return "\n".join([fmt(cells[0]), rule] + [fmt(r) for r in cells[1:]])


def git_revision() -> str:
    """The commit of the working tree (and whether prefeval/ has uncommitted changes), or '?'."""
    import subprocess

    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO_ROOT, capture_output=True, text=True, timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--", "prefeval"], cwd=REPO_ROOT, capture_output=True, text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "?"
    return (head or "?") + (" + uncommitted prefeval/ changes" if dirty else "")


def machine_header() -> str:
    import numpy

    blas = ""
    try:  # numpy >= 1.25
        cfg = numpy.show_config(mode="dicts")
        blas = cfg.get("Build Dependencies", {}).get("blas", {}).get("name", "")
    except Exception:  # pragma: no cover
        pass
    return (
        f"prefeval at {git_revision()}; python {platform.python_version()}, torch {torch.__version__} ({torch.get_num_threads()} threads), "
        f"numpy {numpy.__version__}{' (' + blas + ')' if blas else ''}, {os.cpu_count()} CPUs, "
        f"{available_memory() / 2**30:.1f} GiB available, load average {os.getloadavg()[0]:.2f} (other processes slow every timing)"
    )


def seconds(x: float | None) -> str:
    if x is None:
        return "-"
    if x >= 100:
        return f"{x:.0f}"
    if x >= 1:
        return f"{x:.2f}"
    if x >= 0.01:
        return f"{x:.3f}"
    return f"{x * 1e3:.2f}ms"


# -- memory --------------------------------------------------------------------------------------
def available_memory() -> int:
    """Bytes the kernel reports as available (MemAvailable)."""
    with open("/proc/meminfo") as f:
        for line in f:
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    return 0  # pragma: no cover


def rss() -> int:
    """Resident set size of this process, bytes."""
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


class PeakRSS:
    """Peak RSS growth over a block, sampled by a thread every ``interval`` seconds.

    Approximate: a short spike between samples can be missed, and memory the allocator kept
    from earlier work is reused without showing as growth.
    """

    def __init__(self, interval: float = 0.005) -> None:
        self.interval = interval
        self.start = 0
        self.peak = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def _run(self) -> None:
        while not self._stop.is_set():
            self.peak = max(self.peak, rss())
            self._stop.wait(self.interval)

    def __enter__(self) -> PeakRSS:
        self.start = rss()
        self.peak = self.start
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        assert self._thread is not None
        self._thread.join()
        self.peak = max(self.peak, rss())

    @property
    def growth(self) -> int:
        return self.peak - self.start


def gib(n: int | float | None) -> str:
    if n is None:
        return "-"
    return f"{n / 2**30:.2f}"


# -- timing --------------------------------------------------------------------------------------
@contextmanager
def stopwatch():
    """``with stopwatch() as t: ...`` then ``t()`` is the elapsed seconds."""
    begin = time.perf_counter()
    end = None

    def elapsed():
        return (end if end is not None else time.perf_counter()) - begin

    yield elapsed
    end = time.perf_counter()


class IterationClock:
    """A ``progress`` callback for learn_rewards that records the time of every iteration end."""

    def __init__(self) -> None:
        self.stamps: list[float] = []
        self.cpu_stamps: list[float] = []

    def __call__(self, iteration: int, n_active: int) -> None:
        self.stamps.append(time.perf_counter())
        self.cpu_stamps.append(time.process_time())

    def intervals(self) -> np.ndarray:
        """Seconds between consecutive iteration ends: each is one full training iteration."""
        return np.diff(np.asarray(self.stamps))

    def cpu_intervals(self) -> np.ndarray:
        """The process's CPU seconds in each iteration: what other processes' load changes least."""
        return np.diff(np.asarray(self.cpu_stamps))


# -- demonstrations ------------------------------------------------------------------------------
def sample_demonstrations(
    mdp: TabularMDP,
    *,
    n_trajectories: int,
    length: int,
    rng: np.random.Generator,
    policies: list[torch.Tensor] | None = None,
    column: int = 0,
    participant: str = "P",
) -> DemonstrationSet:
    """Sample trajectories by simulating the MDP.

    ``policies`` (``soft_value_iteration(...).policies``: T tensors [S, A, B] of action
    probabilities) gives the policy, time-indexed when T > 1 (column ``column`` of the batch);
    None is the uniform random policy.
    Start states are drawn from ``mdp.start``. Trajectories stop early in terminal states.
    """
    n_actions = mdp.n_actions
    starts = rng.choice(mdp.n_states, size=n_trajectories, p=mdp.start / mdp.start.sum())
    states = [starts]
    actions = []
    alive = np.ones(n_trajectories, dtype=bool)
    lengths = np.full(n_trajectories, length)
    s = starts.copy()
    for t in range(length):
        if policies is None:
            a = rng.integers(0, n_actions, size=n_trajectories)
        else:
            pi = policies[min(t, len(policies) - 1)]
            probs = pi[torch.as_tensor(s), :, column].double().numpy()
            cum = np.cumsum(probs, axis=1)
            u = rng.random(n_trajectories)[:, None] * cum[:, -1:]
            a = np.minimum((u > cum).sum(axis=1), n_actions - 1)
        p = mdp.probabilities[s, a]  # [n, U]
        cum = np.cumsum(p, axis=1)
        u = rng.random(n_trajectories)[:, None] * np.maximum(cum[:, -1:], 1e-300)
        slot = np.minimum((u > cum).sum(axis=1), p.shape[1] - 1)
        s2 = mdp.successors[s, slot]
        ended = alive & mdp.terminal[s]
        lengths[ended] = np.minimum(lengths[ended], t)
        alive &= ~mdp.terminal[s]
        actions.append(a)
        states.append(s2)
        s = np.where(alive, s2, s)
    states = np.stack(states, axis=1)
    actions = np.stack(actions, axis=1)
    trajectories = tuple(
        Trajectory(states=states[i, : lengths[i] + 1].astype(np.int64), actions=actions[i, : lengths[i]].astype(np.int64))
        for i in range(n_trajectories)
        if lengths[i] > 0
    )
    return DemonstrationSet(participant=participant, trajectories=trajectories)
