"""The study report's figures: α of every participant against β, verdict counts, training curves.

Each function takes the report's plain rows (``service.read.reports.study_report``) and returns a
matplotlib Figure on the Agg canvas, outside pyplot, so nothing global is touched;
``write_study_figures`` saves each as PNG and SVG. matplotlib is imported on first use.
"""

from __future__ import annotations

import io
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from matplotlib.figure import Figure

VERDICT_STYLE = {
    # verdict: (colour, marker); colour-blind-safe pairs from matplotlib's tab10
    "adaptable": ("tab:green", "o"),
    "unadaptable": ("tab:red", "X"),
    "depends": ("tab:orange", "D"),
    "undefined": ("tab:gray", "^"),
}
ADAPTABLE_FILL = "#d9f0d3"
MAX_STRIP_GROUPS = 30  # more groups than this are unreadable on one axis; the rest are left out and said so
FIGURE_NAMES = ("alpha_by_group", "verdict_counts", "training_curves")


@dataclass(frozen=True)
class StripGroups:
    """Participants split for the figures: the first --by key's values, else batches, else one."""

    by: str
    """The metadata key, ``batch`` or ``study``."""
    labels: list[str]
    members: list[list[Mapping[str, Any]]]


def strip_groups(participants: Sequence[Mapping[str, Any]], *, by: Sequence[str] = ()) -> StripGroups:
    """Group the participant rows as the figures show them, in the report's group order."""
    if by:
        key = by[0]
        value_of = _metadata_value(key)
    elif len({str(p.get("batch")) for p in participants}) > 1:
        key = "batch"

        def value_of(p: Mapping[str, Any]) -> str:
            return str(p.get("batch"))[:8]  # a batch id's prefix, as the CLI prints it
    else:
        key = "study"

        def value_of(p: Mapping[str, Any]) -> str:
            return "all participants"
    found: dict[str, list[Mapping[str, Any]]] = {}
    for p in participants:
        found.setdefault(value_of(p), []).append(p)
    labels = sorted(found) if key != "batch" else list(found)  # batches in submission order
    return StripGroups(by=key, labels=labels, members=[found[label] for label in labels])


def _metadata_value(key: str):
    def value_of(p: Mapping[str, Any]) -> str:
        value = (p.get("metadata") or {}).get(key)
        return "(none)" if value is None else value if isinstance(value, str) else str(value)

    return value_of


def _figure(width: float, height: float) -> Figure:
    # matplotlib on first use: importing the report's modules does not load it.
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    figure = Figure(figsize=(width, height), dpi=100, layout="constrained")
    FigureCanvasAgg(figure)
    return figure


def _shown(groups: StripGroups) -> tuple[list[str], list[list[Mapping[str, Any]]], str]:
    """The groups drawn (at most MAX_STRIP_GROUPS) and a note on those left out."""
    if len(groups.labels) <= MAX_STRIP_GROUPS:
        return groups.labels, groups.members, ""
    left = len(groups.labels) - MAX_STRIP_GROUPS
    return groups.labels[:MAX_STRIP_GROUPS], groups.members[:MAX_STRIP_GROUPS], f" ({left} more groups not drawn)"


MARKER_AREA = 46.0
"""A point's area (points²) in the α strip, shrunk for large groups (``_marker_area``)."""
SWARM_ROWS = 9
"""Rows a beeswarm stacks equal α in (4 above the value, 4 below); past them points overlap."""


def _marker_area(largest_group: int) -> float:
    """Smaller points for larger groups, so that 80 equal α fit in a few rows of one strip."""
    return float(np.clip(MARKER_AREA * 30 / max(largest_group, 1), 14.0, MARKER_AREA))


def swarm_offsets(
    values: np.ndarray, *, diameter: float, half_width: float, directions: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """A beeswarm's (sideways, upwards) offset of each point of one strip, in the units of
    ``values`` (display pixels): points closer than ``diameter`` in value are laid side by side,
    alternately right and left of the strip's centre, up to ``half_width``; where a row is full
    (many equal α) the next rows go a point's height further, upwards or downwards as the
    ``directions`` (+1, −1) of the row's first point say (0 or none: alternately), at most
    SWARM_ROWS. Linear in the points: they are put in bins of one diameter, each filled in
    value order."""
    values = np.asarray(values, dtype=float)
    directions = np.zeros(len(values)) if directions is None else np.asarray(directions, dtype=float)
    dx, dy = np.zeros(len(values)), np.zeros(len(values))
    # A row's places, in the order they fill: 0, +1, −1, +2, … and, in the rows between
    # (hexagonal packing), +½, −½, +1½, …; none past half_width.
    reach = int(half_width // diameter)
    centred = np.array([0.0] + [sign * k for k in range(1, reach + 1) for sign in (1, -1)])
    halves = np.array([sign * (k - 0.5) for k in range(1, int(half_width / diameter + 0.5) + 1) for sign in (1, -1)])
    order = np.argsort(values, kind="stable")
    bins = np.floor(values[order] / diameter)
    starts = np.flatnonzero(np.r_[True, bins[1:] != bins[:-1]])
    for start, end in zip(starts, np.r_[starts[1:], len(order)]):
        chosen, direction, row = order[start:end], directions[order[start]], 0
        while len(chosen):
            r = row % SWARM_ROWS  # past the last row, points overlap the first ones again
            level = r * direction if direction else (1 if r % 2 else -1) * ((r + 1) // 2)
            places = halves if level % 2 and len(halves) else centred
            taken, chosen = chosen[: len(places)], chosen[len(places):]
            dx[taken] = places[: len(taken)] * diameter
            dy[taken] = level * diameter * 0.87
            row += 1
    return dx, dy


def _inward(alphas: np.ndarray, beta: float | None) -> np.ndarray:
    """Which way a row of equal α stacks (+1 up, −1 down): away from the lines a verdict turns on
    (β and 1), into the band the α is in, so that a stack never seems to cross one."""
    if beta is None or beta >= 1:
        return np.where(alphas > 1, 1.0, -1.0)
    middle = (beta + 1) / 2
    return np.where(alphas > 1, 1.0, np.where(alphas < beta, -1.0, np.where(alphas >= middle, -1.0, 1.0)))


def _slot_inches(groups: int, largest: int) -> float:
    """The width of one group's strip: wider for large groups (room for 80 equal α in 3 rows),
    the figure at most 12 inches wide unless its groups need 1.1 each."""
    slot = min(max(1.1, 1.1 * largest / 40), 3.0)
    return max(1.1, min(slot, (12 - 2.5) / max(groups, 1)))


def alpha_strip(groups: StripGroups, *, beta: float | None) -> Figure:
    """α of every participant as a strip per group, β as a line, β ≤ α ≤ 1 (adaptable) shaded.

    The points of a strip are a beeswarm (``swarm_offsets``): participants with equal α are
    laid side by side, and at 200 participants a group's equal α do not merge into one bar;
    each point's marker and colour is its verdict.
    """
    labels, members, note = _shown(groups)
    largest = max((len(m) for m in members), default=1)
    figure = _figure(max(5.0, _slot_inches(len(labels), largest) * len(labels) + 2.5), 4.2)
    ax = figure.add_subplot()
    alphas = np.array([float(p["alpha"]) for m in members for p in m]) if members else np.zeros(0)
    low = min(0.0, float(alphas.min()) if alphas.size else 0.0)
    high = max(1.0, float(alphas.max()) if alphas.size else 1.0)
    pad = 0.05 * (high - low)
    if beta is not None:
        # The verdict's band, β ≤ α ≤ 1: an α over 1 is undefined, not adaptable.
        ax.axhspan(beta, 1.0, color=ADAPTABLE_FILL, zorder=0, label="adaptable region (β ≤ α ≤ 1)")
        ax.axhline(beta, color="black", linewidth=1.2, linestyle="--", zorder=1, label=f"β = {beta:.3f}")
    area = _marker_area(largest)
    drawn = {}
    for verdict, (colour, marker) in VERDICT_STYLE.items():
        count = sum(p["verdict"] == verdict for m in members for p in m)
        drawn[verdict] = ax.scatter(
            np.zeros(0), np.zeros(0), s=area, c=colour, marker=marker, edgecolors="black",
            linewidths=0.5 if area > 20 else 0.3, zorder=3, label=f"{verdict} ({count})",
        )
    for i, m in enumerate(members):  # each group's mean α as a short bar
        if m:
            mean = float(np.mean([float(p["alpha"]) for p in m]))
            ax.plot([i - 0.42, i + 0.42], [mean, mean], color="tab:blue", linewidth=2, zorder=2)
    ax.plot([], [], color="tab:blue", linewidth=2, label="group mean α")
    ax.set_xticks(range(len(labels)), [f"{label}\n(n = {len(m)})" for label, m in zip(labels, members)])
    ax.set_xlim(-0.6, max(len(labels), 1) - 0.4)
    ax.set_ylim(low - pad, high + pad)
    ax.set_ylabel("α")
    ax.set_xlabel(groups.by if groups.by != "study" else "")
    ax.set_title(f"α of each participant by {groups.by}{note}", fontsize=11)
    ax.grid(axis="y", alpha=0.3)
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, frameon=False)
    # The swarm is laid out in pixels, so the layout (legend, labels) comes first.
    figure.draw_without_rendering()
    box = ax.get_window_extent()
    x_pixels = box.width / np.ptp(ax.get_xlim())
    y_pixels = box.height / np.ptp(ax.get_ylim())
    diameter = np.sqrt(area) * figure.dpi / 72 * 1.05  # a marker's width and a little air
    points: dict[str, list[tuple[float, float]]] = {verdict: [] for verdict in VERDICT_STYLE}
    for i, m in enumerate(members):
        values = np.array([float(p["alpha"]) for p in m])
        dx, dy = swarm_offsets(
            values * y_pixels, diameter=diameter, half_width=0.4 * x_pixels, directions=_inward(values, beta)
        )
        for p, x, y in zip(m, dx, dy):
            points[p["verdict"]].append((i + x / x_pixels, float(p["alpha"]) + y / y_pixels))
    for verdict, collection in drawn.items():
        collection.set_offsets(np.array(points[verdict]).reshape(-1, 2))
    return figure


def verdict_counts(groups: StripGroups) -> Figure:
    """Participants by verdict in each group: grouped bars, each with its count written on it."""
    from matplotlib.ticker import MaxNLocator  # matplotlib: on first use, as in _figure

    labels, members, note = _shown(groups)
    figure = _figure(max(5.0, 1.1 * len(labels) + 2.5), 3.8)
    ax = figure.add_subplot()
    width = 0.8 / len(VERDICT_STYLE)
    x = np.arange(len(labels))
    for k, (verdict, (colour, _)) in enumerate(VERDICT_STYLE.items()):
        counts = [sum(p["verdict"] == verdict for p in m) for m in members]
        offset = (k - (len(VERDICT_STYLE) - 1) / 2) * width
        bars = ax.bar(x + offset, counts, width, color=colour, edgecolor="black", linewidth=0.5, label=verdict)
        ax.bar_label(bars, fontsize=8, padding=1)
    ax.set_xticks(x, [f"{label}\n(n = {len(m)})" for label, m in zip(labels, members)])
    ax.set_ylabel("participants")
    ax.set_xlabel(groups.by if groups.by != "study" else "")
    ax.yaxis.set_major_locator(MaxNLocator(integer=True))
    ax.margins(y=0.15)
    ax.set_title(f"verdicts by {groups.by}{note}", fontsize=11)
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, frameon=False)
    return figure


def training_curves(groups: StripGroups, curves: Mapping[str, Mapping[str, Sequence[float]]]) -> Figure:
    """Each participant's IRL training curve (loss and visitation gap per iteration) overlaid,
    coloured by group. ``curves``: participant → {"loss": [...], "visitation_gap": [...]}."""
    from matplotlib import colormaps  # matplotlib: on first use, as in _figure
    from matplotlib.collections import LineCollection

    labels, members, note = _shown(groups)
    figure = _figure(9.0, 3.6)
    axes = figure.subplots(1, 2)
    palette = colormaps["tab10"]
    titles = {
        "loss": "loss (negative log-likelihood of $D$)",
        "visitation_gap": "visitation gap $|\\mu_D - \\mu_{\\hat{\\pi}}|$",
    }
    for ax, key in zip(axes, ("loss", "visitation_gap")):
        drawn = False
        for g, (label, m) in enumerate(zip(labels, members)):
            lines = [
                np.column_stack([np.arange(1, len(values) + 1), values])
                for p in m
                if (values := np.asarray((curves.get(p["participant"]) or {}).get(key) or [], dtype=float)).size
            ]
            if not lines:
                continue
            drawn = True
            # One LineCollection per group: one artist for thousands of participants.
            ax.add_collection(LineCollection(lines, colors=[palette(g % 10)], linewidths=1.0, alpha=0.6, label=label))
        ax.autoscale()
        ax.set_xlabel("IRL iteration")
        ax.set_title(titles[key], fontsize=10)
        ax.grid(alpha=0.3)
        if drawn and key == "visitation_gap":
            finite = np.concatenate([np.asarray(c.get(key) or [], dtype=float) for c in curves.values()])
            if finite.size and np.all(finite > 0):
                ax.set_yscale("log")
        if not drawn:
            ax.text(0.5, 0.5, "no training curve stored", transform=ax.transAxes, ha="center", va="center")
    if len(labels) > 1 and any(ax.collections for ax in axes):
        axes[1].legend(title=groups.by, loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, frameon=False)
    figure.suptitle(f"training curves of {sum(len(m) for m in members)} participants by {groups.by}{note}", fontsize=11)
    return figure


def figure_bytes(figure: Figure, fmt: str) -> bytes:
    """The figure as PNG or SVG bytes, the SVG without a date and with fixed ids, so that a
    report written again differs where its data does."""
    import matplotlib  # matplotlib: on first use, as in _figure

    buffer = io.BytesIO()
    with matplotlib.rc_context({"svg.hashsalt": "prefeval"}):
        figure.savefig(buffer, format=fmt, metadata={"Date": None} if fmt == "svg" else None)
    return buffer.getvalue()


def key_suffixes(by: Sequence[str]) -> dict[str, str]:
    """Each ``by`` key's figure-name suffix: none for the first (its figures are FIGURE_NAMES),
    ``-KEY`` cleaned to a file name's characters for the others, numbered where two clean alike."""
    suffixes: dict[str, str] = {}
    for k, key in enumerate(by):
        cleaned = re.sub(r"[^\w.\-]", "_", str(key))[:60]
        found, n = cleaned, 1
        while k and f"-{found}" in suffixes.values():
            n += 1
            found = f"{cleaned}-{n}"
        suffixes[key] = "" if k == 0 else f"-{found}"
    return suffixes


def study_figures(
    report: Mapping[str, Any], *, curves: Mapping[str, Mapping[str, Sequence[float]]]
) -> dict[str, Figure]:
    """The report's figures by name: α and the verdict counts by each ``by`` key (named as
    ``key_suffixes`` says; no key: by batch, else one group), then the training curves,
    coloured by the first key's groups."""
    participants = report["participants"]
    figures: dict[str, Figure] = {}
    by = list(report.get("by") or ())
    first = None
    keys: list[tuple[str | None, str]] = list(key_suffixes(by).items()) or [(None, "")]
    for key, suffix in keys:
        groups = strip_groups(participants, by=[key] if key is not None else ())
        first = first or groups
        figures[f"alpha_by_group{suffix}"] = alpha_strip(groups, beta=report.get("beta"))
        figures[f"verdict_counts{suffix}"] = verdict_counts(groups)
    figures["training_curves"] = training_curves(first or strip_groups(participants), curves)
    return figures


def write_study_figures(folder: Path, figures: Mapping[str, Figure]) -> dict[str, dict[str, Path]]:
    """NAME.png and NAME.svg of each figure in ``folder``: {name: {"png": path, "svg": path}}."""
    written: dict[str, dict[str, Path]] = {}
    for name, figure in figures.items():
        written[name] = {}
        for fmt in ("png", "svg"):
            path = folder / f"{name}.{fmt}"
            path.write_bytes(figure_bytes(figure, fmt))
            written[name][fmt] = path
    return written
