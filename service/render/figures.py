"""``reward.png``, the figure logged with each participant's MLflow run, for grid and coin worlds.

Two maps side by side. Left, the task: R as the task defines it per cell (a coin's value where
it is picked up, the terminal reward on the base, walls hatched, coin letters and the base
marked), with π* (optimal under R) and the participant's demonstration(s) drawn as paths.
Right, what was learned: R̂ per cell, with π̂ (optimal under R̂) and the demonstration(s), so
that one sees whether π̂ repeats what the participant did. A reward on actions (r(s, a), or
r(s, a, s′) as its expectation r̄(s, a)) is drawn as each state's mean over its actions, and
the note under the maps says so.

It sits on the MLflow logging path, so a render must be cheap: the figure is drawn once per
MDP (``RewardFigure.for_mdp`` keeps one per MDP), its static pixels kept, and each render
restores them and draws only what changes (R̂, the paths, the title) before encoding the PNG.
matplotlib is imported on first render, so ``import service.render.figures`` stays cheap.
"""

from __future__ import annotations

import logging
import struct
import threading
import weakref
import zlib
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from service.settings import hide_passwords

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

    from prefeval.evaluation import Evaluation
    from prefeval.mdp import TabularMDP

FIGURE_NAME = "reward.png"
MAX_REASON_LENGTH = 6000  # what an MLflow tag value may hold

logger = logging.getLogger(__name__)

_ANNOTATE_CELLS = 100  # write each cell's value when the grid has at most this many cells
_MESH_CELLS = 2500  # R̂ as a mesh of cells up to this many, as an image above (a cost per pixel, not per cell)
_HALO_CELLS = 36  # outline R̂'s values (readable on any colour) up to this many cells
_NUMBER_STEPS = 40  # number a path's steps when it has at most this many
_MAX_DEMONSTRATIONS = 5  # trajectories drawn per participant; the rest are left out and said so
_STAY_LABELS = 12
_CMAP = "viridis"
_WALL = "0.35"
COLOURS = {"demonstration": "#1f5fbf", "optimal": "#1a9641", "learned": "#d7301f"}
"""Path colours: the participant's demonstration(s), π*, π̂."""
_OFFSETS = {"demonstration": (-0.17, 0.02), "optimal": (0.17, -0.1), "learned": (0.17, -0.1)}
"""Where in a cell each path runs (cell units, y down), the demonstration left of the policy
so that paths through one cell stay apart. The step numbers sit at the arcs' middles, on the
cells' borders: below a cell's top by less than the label's distance from it."""
_LABEL_Y = -0.32
"""Where a cell's value is written (cell units above its centre)."""
WIDTH_PX, HEIGHT_PX = 900, 500


class RewardFigure:
    """``reward.png``: R (the task) and R̂ (learned) per cell, with π*, π̂ and the demonstrations.

    Drawn once per MDP and updated for each participant; ``render`` restores the static
    pixels and draws only R̂, the paths and the title. The figure is matplotlib's
    object-oriented kind on the Agg canvas, outside pyplot, so nothing global is touched.
    ``render`` holds a lock: one figure may serve several threads, one at a time.
    """

    _cache: ClassVar[dict[int, tuple[weakref.ref, RewardFigure]]] = {}
    """id(mdp) → (a weak reference to the MDP, its figure); MDPs hash by value, numpy arrays included."""
    _cache_lock: ClassVar[threading.Lock] = threading.Lock()

    def __init__(self, mdp: TabularMDP, *, optimal_policy: np.ndarray | None = None) -> None:
        """``optimal_policy``: π* as [T, S] action indices; without it π* is drawn from each
        evaluation's ``optimal_actions`` (deterministic worlds)."""
        if mdp.cells is None or mdp.grid_shape is None:
            raise ValueError(f"{mdp.name}: a reward figure needs a grid world (RewardFigure.applies_to)")
        rows, cols = mdp.grid_shape
        self.mdp = mdp
        self.cells: np.ndarray = mdp.cells
        """[S, 2] (row, column) of each state."""
        self.shape = (rows, cols)
        self.cell_of_state = self.cells[:, 0].astype(np.int64) * cols + self.cells[:, 1].astype(np.int64)
        """[S] row * cols + col of each state."""
        self.one_state_per_cell = len(np.unique(self.cell_of_state)) == mdp.n_states
        self.task = task_layout(mdp)
        self.true_cells = self.task.reward
        """[rows, cols] R per cell as the task defines it (NaN: a wall)."""
        self.optimal_states = (
            None if optimal_policy is None else _policy_states(mdp, np.asarray(optimal_policy))
        )
        self._lock = threading.Lock()
        self._figure: Figure | None = None  # built on first render
        self._background: Any = None
        self._background_optimal: tuple[int, ...] | None = None
        self.drawn: dict[str, Any] = {}
        """What the last render drew, by name (for tests and for whoever wants the numbers):
        ``learned_cells`` [rows, cols], ``paths`` {kind: [[(row, col), ...], ...]}, ``title``."""

    @classmethod
    def for_mdp(cls, mdp: TabularMDP, *, optimal_policy: np.ndarray | None = None) -> RewardFigure:
        """The figure of ``mdp``, made once and kept while the MDP lives (its static part is
        most of the drawing time)."""
        with cls._cache_lock:
            entry = cls._cache.get(id(mdp))
            figure = entry[1] if entry is not None and entry[0]() is mdp else None
            if figure is None or (optimal_policy is not None and figure.optimal_states is None):
                figure = cls(mdp, optimal_policy=optimal_policy)
                key = id(mdp)
                cls._cache[key] = (weakref.ref(mdp, lambda _: cls._cache.pop(key, None)), figure)
            return figure

    @staticmethod
    def applies_to(mdp: TabularMDP) -> bool:
        return mdp.cells is not None and mdp.grid_shape is not None

    # -- one participant ----------------------------------------------------------------------
    def render(self, evaluation: Evaluation, *, demonstrations: Sequence[Any] | None = None) -> bytes:
        """PNG bytes of the figure for one participant. ``demonstrations``: the participant's
        trajectories (``prefeval.demonstrations.Trajectory`` or state-index arrays), resolved
        already (the form stored on the set's row), drawn as paths; None draws none."""
        with self._lock:
            return self._render(evaluation, demonstrations)

    def _render(self, evaluation: Evaluation, demonstrations: Sequence[Any] | None) -> bytes:
        if self._figure is None:
            self._build()
        assert self._figure is not None
        optimal = self.optimal_states
        if optimal is None and evaluation.optimal_actions:
            optimal = _named_states(self.mdp, evaluation.optimal_actions)
        key = tuple(optimal or ())
        if self._background is None or key != self._background_optimal:
            # π* is static: drawn into the kept pixels, drawn again only if another one comes.
            self._set_path("optimal", [optimal] if optimal else [])
            self._canvas.draw()
            self._background = self._canvas.copy_from_bbox(self._figure.bbox)
            self._background_optimal = key
        state_values, reduced = learned_state_values(self.mdp, np.asarray(evaluation.learned_reward))
        learned = per_cell(values=state_values, cell_of_state=self.cell_of_state, shape=self.shape, how="max")
        low, high = _colour_range(learned)
        if self._learned_mesh:
            self._learned_image.set_array(np.ma.masked_invalid(learned))
        else:
            self._learned_image.set_data(np.ma.masked_invalid(learned))
        self._learned_image.set_clim(low, high)
        self._learned_bar.set([(0, 1.02, _short(high), "black")], va="bottom")
        self._learned_bar_low.set([(0, -0.02, _short(low), "black")], va="top")
        if self._learned_values is not None:
            span = (high - low) or 1.0
            self._learned_values.set([
                (c, r + _LABEL_Y, _short(v), "black" if self._halo or (v - low) / span > 0.6 else "white")
                for (r, c), v in np.ndenumerate(learned) if np.isfinite(v)  # viridis is light at the top
            ])
        states = [_trajectory_states(t) for t in (demonstrations or [])]
        shown = states[:_MAX_DEMONSTRATIONS]
        self._set_path("demonstration", shown)
        self._set_path("learned", [_policy_states(self.mdp, np.asarray(evaluation.learned_policy))])
        more = f" (+{len(states) - len(shown)} not drawn)" if len(states) > len(shown) else ""
        plural = "s" if len(states) != 1 else ""
        note = f"{len(states)} demonstration{plural}{more}" if states else "no demonstration given"
        if reduced:
            note = f"{reduced};  {note}"
        self._note.set([(0.99, 0.085, note, "0.25")], ha="right")
        title = (
            f"{evaluation.participant}:  α = {evaluation.alpha:.3f},  β = {evaluation.beta:.3f}  →  "
            f"{evaluation.verdict} ({evaluation.preference_case.replace('_', ' ')})"
        )
        self._title.set([(0.5, 0.955, title, "black")])
        self.drawn = {
            "true_cells": self.true_cells,
            "learned_cells": learned,
            "paths": {kind: [list(p) for p in paths] for kind, paths in self._paths.items()},
            "title": title,
        }
        self._canvas.restore_region(self._background)
        for artist in self._animated:
            self._figure.draw_artist(artist)
        return _png(self._canvas)

    # -- the static figure --------------------------------------------------------------------
    def _build(self) -> None:
        # matplotlib on first render: a process that never draws never loads it.
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
        from matplotlib.lines import Line2D

        rows, cols = self.shape
        figure = Figure(figsize=(WIDTH_PX / 100, HEIGHT_PX / 100), dpi=100)
        self._canvas = FigureCanvasAgg(figure)
        # A fixed layout (figure fractions): layout engines measure every text on each draw.
        left_ax = figure.add_axes((0.04, 0.2, 0.4, 0.67))
        right_ax = figure.add_axes((0.53, 0.2, 0.4, 0.67))
        self._axes = (left_ax, right_ax)
        self._paths: dict[str, list[list[tuple[int, int]]]] = {}
        self._path_artists: dict[str, list[dict[str, Any]]] = {}

        task = self.task
        self._map_image(left_ax, task.reward, animated=False)
        low, high = _colour_range(task.reward)
        bar = self._colour_bar(figure, left_ax)
        bar_high = _PathTexts(bar, transform=bar.transAxes, size=8.5, animated=False)
        bar_high.set([(0, 1.02, _short(high), "black")], va="bottom")
        bar_low = _PathTexts(bar, transform=bar.transAxes, size=8.5, animated=False)
        bar_low.set([(0, -0.02, _short(low), "black")], va="top")
        left_ax.set_title("$R$: the task", fontsize=11, loc="left")
        self._learned_mesh = rows * cols <= _MESH_CELLS
        self._learned_image = self._map_image(right_ax, np.full(self.shape, np.nan), animated=not self._learned_mesh)
        if self._learned_mesh:
            # R̂ as a mesh of cells over the static image: it draws in a fifth of the time of an
            # image, which is resampled to every pixel of the axes on each render.
            limits = right_ax.get_xlim(), right_ax.get_ylim()
            self._learned_image = right_ax.pcolormesh(
                np.arange(cols + 1) - 0.5, np.arange(rows + 1) - 0.5, np.full(self.shape, np.nan),
                cmap=self._learned_image.get_cmap(), shading="flat", antialiased=False, animated=True,
            )
            right_ax.set_xlim(limits[0])
            right_ax.set_ylim(limits[1])
        bar = self._colour_bar(figure, right_ax)
        self._learned_bar = _PathTexts(bar, transform=bar.transAxes, size=8.5)
        self._learned_bar_low = _PathTexts(bar, transform=bar.transAxes, size=8.5)
        how = "" if self.one_state_per_cell else " (the highest of the cell's states)"
        right_ax.set_title(f"$\\hat{{R}}$: learned{how}", fontsize=11, loc="left")
        for ax in self._axes:
            self._walls(ax)
        self._task_values = self._task_labels(left_ax)
        self._learned_values = None
        if rows * cols <= _ANNOTATE_CELLS:
            # A halo costs a second stroked drawing of every glyph: on larger grids the text
            # takes black or white by the cell's colour instead.
            self._halo = rows * cols <= _HALO_CELLS
            self._learned_values = _PathTexts(
                right_ax, transform=right_ax.transData, size=_font_size(rows, cols) + 1, weight="bold",
                halo=self._halo,
            )
        for kind, ax in (("optimal", left_ax), ("demonstration", left_ax), ("demonstration", right_ax),
                         ("learned", right_ax)):
            self._path_artists.setdefault(kind, []).append(self._path_pool(ax, kind, animated=kind != "optimal"))

        handles = [
            Line2D([], [], color=COLOURS["demonstration"], linewidth=2.4, label="the participant's demonstration"),
            Line2D([], [], color=COLOURS["optimal"], linewidth=2.4, label="$\\pi^*$: optimal under $R$"),
            Line2D([], [], color=COLOURS["learned"], linewidth=2.4, label="$\\hat{\\pi}$: optimal under $\\hat{R}$"),
        ]
        figure.legend(handles=handles, loc="lower left", ncol=3, fontsize=10, frameon=False,
                      bbox_to_anchor=(0.02, 0.045))
        notes = [self.task.note] if self.task.note else []
        notes.append("numbers: steps; square: stays")
        figure.text(0.03, 0.035, ";  ".join(notes), ha="left", va="center", fontsize=9, color="0.25")
        self._note = _PathTexts(figure, transform=figure.transFigure, size=9)
        self._title = _PathTexts(figure, transform=figure.transFigure, size=12.5, weight="bold")
        # Drawn in this order on each render: R̂, the paths' lines, the cells' labels, then the
        # step numbers and stay labels over everything (they say what a path does).
        pools = [pool for kind in ("demonstration", "learned") for pool in self._path_artists[kind]]
        self._animated: list[Any] = [self._learned_image]
        for pool in pools:
            self._animated += [pool["under"], pool["line"], pool["heads"], pool["stays"]]
        for texts in (self._task_values, self._learned_values, self._learned_bar, self._learned_bar_low, self._note,
                      self._title):
            if texts is not None:
                self._animated += texts.collections
        for pool in pools:
            self._animated += [pool["badges"], *pool["numbers"].collections, *pool["stay_texts"].collections]
        self._figure = figure

    def _map_image(self, ax: Axes, values: np.ndarray, *, animated: bool):
        from matplotlib import colormaps  # matplotlib: on first render, as in _build

        rows, cols = self.shape
        cmap = colormaps[_CMAP].with_extremes(bad=_WALL)
        image = ax.imshow(np.ma.masked_invalid(values), cmap=cmap, interpolation="nearest", animated=animated)
        image.set_clim(*_colour_range(values))
        ax.set_xticks(range(cols) if cols <= 20 else [])
        ax.set_yticks(range(rows) if rows <= 20 else [])
        ax.tick_params(labelsize=8, length=0)
        if rows * cols <= 400:  # cell borders; on a large grid a tick per cell would be most of the build
            ax.set_xticks(np.arange(-0.5, cols, 1), minor=True)
            ax.set_yticks(np.arange(-0.5, rows, 1), minor=True)
            ax.grid(which="minor", color="white", linewidth=1.0)
            ax.tick_params(which="minor", length=0)
        return image

    def _colour_bar(self, figure: Figure, ax: Axes) -> Axes:
        """A colour bar's axes beside ``ax``; its two end labels are path texts (a real colour
        bar's ticks would redraw its axis on every render)."""
        box = ax.get_position()
        cax = figure.add_axes((box.x1 + 0.008, box.y0 + 0.1 * box.height, 0.012, 0.8 * box.height))
        cax.imshow(np.linspace(1, 0, 128)[:, None], aspect="auto", cmap=_CMAP)
        cax.set_xticks([])
        cax.set_yticks([])
        return cax

    def _walls(self, ax: Axes) -> None:
        from matplotlib.collections import PatchCollection  # matplotlib: on first render, as in _build
        from matplotlib.patches import Rectangle

        walls = np.argwhere(~np.isfinite(self.true_cells))
        if 0 < len(walls) <= 2500:
            ax.add_collection(PatchCollection(
                [Rectangle((c - 0.5, r - 0.5), 1, 1) for r, c in walls],
                facecolor=_WALL, edgecolor="0.2", hatch="//", linewidth=0.0,
            ))

    def _task_labels(self, ax: Axes) -> _PathTexts | None:
        """On the task map: each cell's R with its coin letter or the base ("Q  +25"), drawn
        over the paths on each render (path texts cost next to nothing); walls say so."""
        rows, cols = self.shape
        task = self.task
        if rows * cols > _ANNOTATE_CELLS:
            if task.start is not None:
                ax.plot(task.start[1], task.start[0], "*", color="white", markersize=12, markeredgecolor="k")
            return None
        size = _font_size(rows, cols)
        items = []
        for (r, c), value in np.ndenumerate(task.reward):
            if not np.isfinite(value):
                ax.text(c, r, "wall", ha="center", va="center", fontsize=size - 1, color="white")
                continue
            letter = task.letters[r][c] if task.letters is not None else ""
            if (r, c) == task.start and letter == "":
                letter = task.start_letter
            items.append((c, r + _LABEL_Y, f"{letter}  {_signed(value)}" if letter else _signed(value), "black"))
        labels = _PathTexts(ax, transform=ax.transData, size=size + 1, weight="bold", halo=True)
        labels.set(items)
        return labels

    def _path_pool(self, ax: Axes, kind: str, *, animated: bool) -> dict[str, Any]:
        """The artists of one path kind on one axes: the arcs (one line), their arrowheads (one
        collection), stay squares, number badges and the numbers and stay labels as path texts."""
        from matplotlib.collections import PolyCollection  # matplotlib: on first render, as in _build

        colour = COLOURS[kind]
        # A white line under the coloured one keeps the path visible on any cell colour.
        (under,) = ax.plot([], [], color="white", linewidth=4.4, solid_capstyle="round", animated=animated, zorder=4)
        (line,) = ax.plot([], [], color=colour, linewidth=2.2, solid_capstyle="round", animated=animated, zorder=4)
        heads = PolyCollection([], facecolors=colour, edgecolors="none", animated=animated, zorder=5)
        ax.add_collection(heads, autolim=False)
        (stays,) = ax.plot([], [], "s", markersize=11, markerfacecolor="none", markeredgecolor=colour,
                           markeredgewidth=2.0, animated=animated, zorder=5)
        size = 8.0 if max(self.shape) <= 6 else 6.5
        (badges,) = ax.plot([], [], "o", markersize=size + 6.5, color=colour, markeredgecolor="white",
                            markeredgewidth=0.8, animated=animated, zorder=6)
        numbers = _PathTexts(ax, transform=ax.transData, size=size, weight="bold", zorder=7, animated=animated)
        stay_texts = _PathTexts(ax, transform=ax.transData, size=size + 0.5, weight="bold", zorder=7,
                                animated=animated, halo=True)
        return {"under": under, "line": line, "heads": heads, "stays": stays, "badges": badges, "numbers": numbers,
                "stay_texts": stay_texts, "animated": animated}

    def _set_path(self, kind: str, paths: Sequence[Sequence[int] | np.ndarray]) -> None:
        """Point the artists of ``kind`` at ``paths`` (state sequences): arcs from cell to cell,
        an arrowhead at each arc's end, a square where the agent stays; steps numbered when
        there is one path of at most _NUMBER_STEPS steps."""
        cells = [self.cells[np.asarray(p, dtype=np.int64)] for p in paths if len(p)]
        self._paths[kind] = [[(int(r), int(c)) for r, c in cs] for cs in cells]
        dx, dy = _OFFSETS[kind]
        lines: list[np.ndarray] = []
        heads: list[np.ndarray] = []
        labels: list[tuple[float, float, str, str]] = []
        stayed: dict[tuple[float, float], list[str]] = {}
        numbered = len(cells) == 1 and len(cells[0]) - 1 <= _NUMBER_STEPS
        for cs in cells:
            x, y = cs[:, 1].astype(float) + dx, cs[:, 0].astype(float) + dy
            start, end = np.column_stack([x[:-1], y[:-1]]), np.column_stack([x[1:], y[1:]])
            moved = np.any(start != end, axis=1)
            arcs, tips, middles = _arcs(start[moved], end[moved])
            lines.append(arcs)
            heads.append(tips)
            steps = np.arange(1, len(start) + 1)
            for (sx, sy), t in zip(start[~moved], steps[~moved]):
                stayed.setdefault((float(sx), float(sy)), []).append(str(int(t)))
            if numbered:
                labels += [(float(mx), float(my), str(int(t)), "white") for (mx, my), t in zip(middles, steps[moved])]
        points = np.concatenate(lines) if lines else np.zeros((0, 2))
        tips = np.concatenate(heads) if heads else np.zeros((0, 3, 2))
        squares = list(stayed)
        # Beside the square, away from the middle of the cell, where the other path keeps.
        outward = 0.11 if dx > 0 else -0.11
        stay_labels = [(sx + outward, sy, "stay " + ",".join(t), COLOURS[kind]) for (sx, sy), t in stayed.items()]
        for pool in self._path_artists[kind]:
            pool["under"].set_data(points[:, 0], points[:, 1])
            pool["line"].set_data(points[:, 0], points[:, 1])
            pool["heads"].set_verts(list(tips))
            pool["stays"].set_data([p[0] for p in squares], [p[1] for p in squares])
            pool["badges"].set_data([lab[0] for lab in labels], [lab[1] for lab in labels])
            pool["numbers"].set(labels)
            pool["stay_texts"].set(stay_labels if numbered else [], ha="left" if dx > 0 else "right")


class _PathTexts:
    """Many short texts drawn as one PathCollection of glyph outlines (TextPath): a hundred
    of them draw in the time one matplotlib Text takes, which lays itself out on every draw.
    ``halo``: a white outline under the glyphs (a second collection), readable on any colour."""

    def __init__(self, parent, *, transform, size: float, weight: str = "normal", zorder: float = 6,
                 animated: bool = True, halo: bool = False) -> None:
        from matplotlib.collections import PathCollection  # matplotlib: on first render, as in _build
        from matplotlib.font_manager import FontProperties
        from matplotlib.transforms import Affine2D

        self._font = FontProperties(size=size, weight=weight)
        self._shapes: dict[str, Any] = {}  # alignment and text → its path, aligned
        self._digit_height: tuple[float, float] | None = None
        figure = parent if getattr(parent, "figure", None) is None else parent.figure
        made = []
        for layer in (["halo"] if halo else []) + ["text"]:
            collection = PathCollection(
                [], offsets=np.zeros((0, 2)), offset_transform=transform, transform=Affine2D().scale(figure.dpi / 72),
                zorder=zorder, animated=animated,
            )
            if layer == "halo":
                collection.set_facecolor("white")
                collection.set_edgecolor("white")
                collection.set_linewidth(1.8)
            else:
                collection.set_edgecolor("none")
            collection.set_clip_on(False)  # colour-bar labels sit outside their axes
            # Two urls (Agg ignores them) keep matplotlib off its one-path shortcut, whose size
            # check walks every Bézier segment of the outline: a title's 5,000, 6 ms a render.
            collection.set_urls([None, None])
            if hasattr(parent, "add_collection"):
                parent.add_collection(collection, autolim=False)
            else:
                parent.add_artist(collection)
            made.append(collection)
        self.collections = made
        """The artists to draw, halo first."""
        self.items: list[tuple[float, float, str]] = []

    def _shape(self, text: str, ha: str, va: str):
        key = f"{ha}{va}{text}"
        if key not in self._shapes:
            from matplotlib.path import Path as MplPath  # matplotlib: on first render, as in _build
            from matplotlib.textpath import TextPath

            path = TextPath((0, 0), text, prop=self._font)
            # The control points' box: close enough to align by, and a tenth of get_extents' time.
            xs = path.vertices[:, 0] if len(path.vertices) else np.zeros(1)
            x0, x1 = float(xs.min()), float(xs.max())
            if self._digit_height is None:  # centre every text on the digits' height, so that rows line up
                digit = TextPath((0, 0), "0", prop=self._font).vertices[:, 1]
                self._digit_height = (float(digit.min()), float(digit.max()))
            y0, y1 = self._digit_height
            dx = {"left": -x0, "center": -(x0 + x1) / 2, "right": -x1}[ha]
            dy = {"bottom": -y0, "center": -(y0 + y1) / 2, "top": -y1}[va]
            # The offsets carry the position; the glyphs stay upright, in points, whatever the axes' direction.
            self._shapes[key] = MplPath(path.vertices + np.array([dx, dy]), path.codes)
        return self._shapes[key]

    def set(self, items: Sequence[tuple[float, float, str, Any]], *, ha: str = "center", va: str = "center") -> None:
        """Draw ``items``: (x, y, text, colour) each, x and y in the transform given."""
        shown = [i for i in items if i[2]]
        self.items = [(x, y, t) for x, y, t, _ in shown]
        paths = [self._shape(t, ha, va) for _, _, t, _ in shown]
        offsets = np.array([(x, y) for x, y, _, _ in shown]).reshape(-1, 2)
        for collection in self.collections:
            collection.set_paths(paths)
            collection.set_offsets(offsets)
        self.collections[-1].set_facecolor([c for *_, c in shown] or "none")


def _arcs(start: np.ndarray, end: np.ndarray, rad: float = 0.3) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Quadratic Bézier arcs from each start to each end point ([n, 2] each), all at once:
    (polyline points with NaN between arcs [n * 10, 2], arrowhead triangles [n, 3, 2],
    arc midpoints [n, 2]). The arc bulges to one side, so there and back are two arcs."""
    n = len(start)
    if n == 0:
        return np.zeros((0, 2)), np.zeros((0, 3, 2)), np.zeros((0, 2))
    chord = end - start
    normal = np.column_stack([chord[:, 1], -chord[:, 0]])  # perpendicular, same length as the chord
    control = (start + end) / 2 + rad * normal
    t = np.linspace(0.0, 0.86, 9)[None, :, None]  # stop short of the end: the arrowhead fills the gap
    points = (1 - t) ** 2 * start[:, None] + 2 * (1 - t) * t * control[:, None] + t**2 * end[:, None]
    tangent = end - control
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    side = np.column_stack([-tangent[:, 1], tangent[:, 0]])
    base = end - 0.2 * tangent
    tips = np.stack([end - 0.03 * tangent, base + 0.09 * side, base - 0.09 * side], axis=1)
    separated = np.concatenate([points, np.full((n, 1, 2), np.nan)], axis=1).reshape(-1, 2)
    middles = 0.25 * start + 0.5 * control + 0.25 * end
    return separated, tips, middles


def _png(canvas) -> bytes:
    """The canvas as an RGBA PNG: rows unfiltered, zlib level 1. On this figure that is a
    fifth of the time of PIL's encoder at its fastest level (5 against 26 ms, 2 cores) for a
    file of about the same size; RGBA because the canvas is, so the rows are one plain copy
    (dropping alpha costs more in the strided copy than zlib saves). The format is PNG's
    plainest (one IHDR, one IDAT, IEND), which every reader takes."""
    rgba = np.asarray(canvas.buffer_rgba())
    height, width, _ = rgba.shape
    rows = np.empty((height, 1 + 4 * width), dtype=np.uint8)  # each row: filter type 0, then its pixels
    rows[:, 0] = 0
    rows[:, 1:] = rgba.reshape(height, -1)

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    header = struct.pack(">IIBBBBB", width, height, 8, 6, 0, 0, 0)  # 8 bits, RGBA, no interlace
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(rows.data, 1)) + chunk(
        b"IEND", b""
    )


def _font_size(rows: int, cols: int) -> float:
    return float(np.clip(40 / max(rows, cols, 1), 6.5, 11))


def _short(value: float) -> str:
    return f"{value:.3g}" if np.isfinite(value) else ""


def _signed(value: float) -> str:
    """A reward as the task states it: +25, −1, 0."""
    if value == 0:
        return "0"
    text = f"{abs(value):.4g}"
    return ("+" if value > 0 else "−") + text


def _colour_range(values: np.ndarray) -> tuple[float, float]:
    finite = values[np.isfinite(values)]
    if finite.size == 0:
        return 0.0, 1.0
    low, high = float(finite.min()), float(finite.max())
    return (low - 0.5, high + 0.5) if high - low < 1e-12 else (low, high)


def _trajectory_states(trajectory: Any) -> np.ndarray:
    return np.asarray(getattr(trajectory, "states", trajectory), dtype=np.int64)


def _policy_states(mdp: TabularMDP, policy: np.ndarray) -> list[int]:
    from prefeval.planning import policy_path  # torch: lazy, so that importing the figures does not load it

    return policy_path(mdp=mdp, actions=policy)[0]


def _named_states(mdp: TabularMDP, actions: Sequence[str | int]) -> list[int]:
    """The states a sequence of actions visits from the most likely start, each action to its
    most likely successor (the actions an evaluation names in a deterministic world)."""
    state = int(np.argmax(mdp.start))
    states = [state]
    for name in actions:
        a = mdp.action_index(name) if isinstance(name, str) else int(name)
        state = int(mdp.successors[state, np.argmax(mdp.probabilities[state, a])])
        states.append(state)
    return states


class TaskLayout:
    """What the task map shows, per cell: R as the task defines it, coin letters, base, walls."""

    def __init__(
        self, *, reward: np.ndarray, letters: list[list[str]] | None, start: tuple[int, int] | None,
        start_letter: str, finish: tuple[int, int] | None, note: str,
    ) -> None:
        self.reward = reward
        """[rows, cols] the reward of arriving in the cell as the task pays it (NaN: a wall)."""
        self.letters = letters
        """[rows][cols] the coin letter or "B" for the base, "" elsewhere; None for worlds without coins."""
        self.start = start
        self.start_letter = start_letter
        self.finish = finish
        """The cell where arriving ends the task with the terminal reward, if there is one."""
        self.note = note
        """What the map cannot show, e.g. the coin world's stay penalty."""


def task_layout(mdp: TabularMDP) -> TaskLayout:
    """The task's R per cell: of every move into the cell from another cell, the reward of
    largest magnitude. That is a coin's value where it is picked up, the terminal reward on the
    base when the task ends, and r(s') in worlds that pay on arrival; never an average over
    the cell's states, which mixes in the arrivals that pay nothing (a coin already taken).
    Stays and moves into a wall pay a cost of the action, written as a note."""
    rows, cols = mdp.grid_shape or (0, 0)
    n_cells = rows * cols
    assert mdp.cells is not None
    cell = mdp.cells[:, 0].astype(np.int64) * cols + mdp.cells[:, 1].astype(np.int64)
    # 0 to start with: the largest and smallest arrival reward with 0 among them, which is the
    # same pick of largest magnitude, and only the (few) transitions that pay need the
    # unbuffered ufunc.at; the rest just mark their cell reached.
    high, low = np.zeros(n_cells), np.zeros(n_cells)
    reached = np.zeros(n_cells, dtype=bool)
    goal_value = np.full(n_cells, np.nan)
    live = ~mdp.terminal
    moving = (cell[mdp.successors] != cell[:, None]) & live[:, None]  # [S, U] bool
    for u in range(mdp.successors.shape[1]):  # slot by slot: O(S) memory on worlds of millions of states
        for a in range(mdp.n_actions):
            use = np.flatnonzero(moving[:, u] & (mdp.probabilities[:, a, u] > 0))
            if not use.size:
                continue
            target = mdp.successors[use, u]
            into = cell[target]
            reached[into] = True
            reward = mdp.rewards[use, a, u]
            pays = reward != 0
            if pays.any():
                np.maximum.at(high, into[pays], reward[pays])
                np.minimum.at(low, into[pays], reward[pays])
                to_goal = pays & mdp.goal[target]
                goal_value[into[to_goal]] = reward[to_goal]
    reward = np.where(np.abs(high) >= np.abs(low), high, low)
    has_state = np.bincount(cell, minlength=n_cells) > 0
    unreached = has_state & ~reached
    if unreached.any():  # a cell with a state but no arrival from elsewhere (a start never re-entered)
        fallback = per_cell(values=arrival_true_reward(mdp), cell_of_state=cell, shape=(rows, cols)).ravel()
        reward = np.where(unreached, fallback, reward)
    reward = np.where(has_state, reward, np.nan).reshape(rows, cols)

    start_state = int(np.argmax(mdp.start))
    single_start = np.count_nonzero(mdp.start) == 1
    start = (int(mdp.cells[start_state, 0]), int(mdp.cells[start_state, 1])) if single_start else None
    finish = None
    finishing = np.flatnonzero(np.isfinite(goal_value))
    if len(finishing) == 1:
        finish = (int(finishing[0] // cols), int(finishing[0] % cols))

    letters = None
    note = ""
    if "coin_type" in mdp.feature_names:  # the coin world: coin letters from its coin types' names
        names = [n.removeprefix("count_") for n in mdp.feature_names if n.startswith("count_")]
        printed = mdp.features[:, mdp.feature_names.index("coin_type")].astype(np.int64)
        type_of_cell = np.zeros(n_cells, dtype=np.int64)
        type_of_cell[cell] = printed
        letters = [["" for _ in range(cols)] for _ in range(rows)]
        for index in np.flatnonzero(type_of_cell):
            name = names[type_of_cell[index] - 1] if type_of_cell[index] - 1 < len(names) else "?"
            letters[index // cols][index % cols] = name[:1].upper()
        if start is not None:
            letters[start[0]][start[1]] = "B"
        parts = [", ".join(f"{n[:1].upper()} {n}" for n in names)]
        if finish is not None:
            parts.append(f"B base, {_signed(float(reward[finish]))} when the task is done")
        if "Stay" in mdp.action_names:
            stay = mdp.action_index("Stay")
            penalties = mdp.rewards[live, stay, :][mdp.probabilities[live, stay, :] > 0]
            if penalties.size and np.all(penalties == penalties[0]) and penalties[0] != 0:
                parts.append(f"Stay or a wall: {_signed(float(penalties[0]))}")
        note = "; ".join(x for x in parts if x)
    return TaskLayout(reward=reward, letters=letters, start=start, start_letter="S" if letters is None else "B",
                      finish=finish, note=note)


def arrival_true_reward(mdp: TabularMDP) -> np.ndarray:
    """[S] the expected true reward of arriving in each state from another state.

    R(s, a, s') averaged over every transition into s', weighted by its probability. Moves
    that stay in place (Stay, a wall) are left out where a state has other arrivals: their
    cost belongs to the action, not to the state (the coin world's stay penalty).
    """
    n = mdp.n_states
    weight, total = np.zeros(n), np.zeros(n)  # arrivals from other states
    weight_all, total_all = np.zeros(n), np.zeros(n)  # every arrival, stays included
    stays = mdp.successors == np.arange(n)[:, None]  # [S, U]
    for u in range(mdp.successors.shape[1]):  # slot by slot: O(S) memory on worlds of millions of states
        target, moved = mdp.successors[:, u], ~stays[:, u]
        for a in range(mdp.n_actions):
            p = mdp.probabilities[:, a, u]
            pr = p * mdp.rewards[:, a, u]
            weight_all += np.bincount(target, weights=p, minlength=n)
            total_all += np.bincount(target, weights=pr, minlength=n)
            weight += np.bincount(target[moved], weights=p[moved], minlength=n)
            total += np.bincount(target[moved], weights=pr[moved], minlength=n)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(weight > 0, total / weight, np.where(weight_all > 0, total_all / weight_all, np.nan))


def learned_state_values(mdp: TabularMDP, learned_reward: np.ndarray) -> tuple[np.ndarray, str | None]:
    """([S] a value per state to draw R̂ by, how it was made from R̂ or None): a state reward as
    it is; r(s, a) [S, A] as the mean over the actions of s; r(s, a, s′) [S, A, U] as the mean
    over the actions of its expectation Σ_u T(s, a, u) r(s, a, u). Terminal states, which do
    not act, are NaN for the last two."""
    reward = np.asarray(learned_reward, dtype=np.float64)
    if reward.ndim == 1:
        return reward, None
    if reward.ndim == 3:
        reward = (mdp.probabilities * reward).sum(axis=-1)
        how = "learned r(s, a, s'): per state, the mean over actions of its expectation"
    else:
        how = "learned r(s, a): per state, the mean over actions"
    values: np.ndarray = np.where(mdp.terminal, np.nan, reward.mean(axis=1))
    return values, how


def per_cell(
    *, values: np.ndarray, cell_of_state: np.ndarray, shape: tuple[int, int], how: str = "mean"
) -> np.ndarray:
    """[rows, cols] the mean (or ``how="max"``: the highest) over each cell's states of a
    per-state value; NaN where no state is."""
    n_cells = shape[0] * shape[1]
    finite = np.isfinite(values)
    if how == "max":
        out = np.full(n_cells, -np.inf)
        np.maximum.at(out, cell_of_state[finite], values[finite])
        return np.where(np.isfinite(out), out, np.nan).reshape(shape)
    count = np.bincount(cell_of_state[finite], minlength=n_cells)
    total = np.bincount(cell_of_state[finite], weights=values[finite], minlength=n_cells)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, total / np.maximum(count, 1), np.nan).reshape(shape)


def draw_figure(
    figure: RewardFigure, *, evaluation: Evaluation, demonstrations: Sequence[Any] | None = None,
) -> tuple[bytes | None, str | None]:
    """(``reward.png`` of one participant, None); on failure (None, the reason, on one line with
    passwords hidden: the run is tagged with it)."""
    try:
        png = figure.render(evaluation) if demonstrations is None else figure.render(
            evaluation, demonstrations=demonstrations
        )
    except Exception as exc:  # a plotting bug must not keep the run from being logged, ever
        logger.warning("%s of participant %r not drawn", FIGURE_NAME, evaluation.participant, exc_info=True)
        return None, hide_passwords(" ".join(f"{type(exc).__name__}: {exc}".split()))[:MAX_REASON_LENGTH]
    return png, None
