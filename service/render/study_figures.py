"""The study report's figures: α of every participant against β, verdict counts, training curves.

Each function takes the report's plain rows (``service.read.reports.study_report``) and returns a
matplotlib Figure on the Agg canvas, outside pyplot, so nothing global is touched;
``write_study_figures`` saves each as PNG and SVG. matplotlib is imported on first use.
"""

from __future__ import annotations

import io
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


def alpha_strip(groups: StripGroups, *, beta: float | None, seed: int = 0) -> Figure:
    """α of every participant as a strip per group, β as a line, β ≤ α ≤ 1 (adaptable) shaded.

    Points are jittered sideways, seeded, so that participants with equal α stay visible;
    each point's marker and colour is its verdict.
    """
    labels, members, note = _shown(groups)
    figure = _figure(max(5.0, 1.1 * len(labels) + 2.5), 4.2)
    ax = figure.add_subplot()
    rng = np.random.default_rng(seed)
    alphas = np.array([float(p["alpha"]) for m in members for p in m]) if members else np.zeros(0)
    low = min(0.0, float(alphas.min()) if alphas.size else 0.0)
    high = max(1.0, float(alphas.max()) if alphas.size else 1.0)
    pad = 0.05 * (high - low)
    if beta is not None:
        # The verdict's band, β ≤ α ≤ 1: an α over 1 is undefined, not adaptable.
        ax.axhspan(beta, 1.0, color=ADAPTABLE_FILL, zorder=0, label="adaptable region (β ≤ α ≤ 1)")
        ax.axhline(beta, color="black", linewidth=1.2, linestyle="--", zorder=1, label=f"β = {beta:.3f}")
    for verdict, (colour, marker) in VERDICT_STYLE.items():
        xs, ys = [], []
        for i, m in enumerate(members):
            chosen = [float(p["alpha"]) for p in m if p["verdict"] == verdict]
            xs += list(i + rng.uniform(-0.18, 0.18, len(chosen)))
            ys += chosen
        count = len(ys)
        ax.scatter(
            xs, ys, s=46, c=colour, marker=marker, edgecolors="black", linewidths=0.5, zorder=3,
            label=f"{verdict} ({count})",
        )
    for i, m in enumerate(members):  # each group's mean α as a short bar
        if m:
            mean = float(np.mean([float(p["alpha"]) for p in m]))
            ax.plot([i - 0.3, i + 0.3], [mean, mean], color="tab:blue", linewidth=2, zorder=2)
    ax.plot([], [], color="tab:blue", linewidth=2, label="group mean α")
    ax.set_xticks(range(len(labels)), [f"{label}\n(n = {len(m)})" for label, m in zip(labels, members)])
    ax.set_xlim(-0.6, max(len(labels), 1) - 0.4)
    ax.set_ylim(low - pad, high + pad)
    ax.set_ylabel("α")
    ax.set_xlabel(groups.by if groups.by != "study" else "")
    ax.set_title(f"α of each participant by {groups.by}{note}", fontsize=11)
    ax.grid(axis="y", alpha=0.3)
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, frameon=False)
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


def study_figures(
    report: Mapping[str, Any], *, curves: Mapping[str, Mapping[str, Sequence[float]]]
) -> dict[str, Figure]:
    """The report's figures by name (FIGURE_NAMES), grouped as ``strip_groups`` says."""
    groups = strip_groups(report["participants"], by=report.get("by") or ())
    return {
        "alpha_by_group": alpha_strip(groups, beta=report.get("beta"), seed=int(report.get("seed") or 0)),
        "verdict_counts": verdict_counts(groups),
        "training_curves": training_curves(groups, curves),
    }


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
