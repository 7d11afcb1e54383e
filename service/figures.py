"""``reward.png``, the figure logged with each participant's MLflow run: the true and the
learned reward per grid cell side by side, with the learned policy drawn on both.

matplotlib is imported on first render, so ``import service.figures`` stays cheap.
"""

from __future__ import annotations

import io
import logging
import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from service.settings import hide_passwords

if TYPE_CHECKING:
    from matplotlib.figure import Figure

    from prefeval.evaluation import Evaluation
    from prefeval.mdp import TabularMDP

FIGURE_NAME = "reward.png"
MAX_REASON_LENGTH = 6000  # what an MLflow tag value may hold

logger = logging.getLogger(__name__)

_DIRECTIONS = {"Up": (0.0, -1.0), "Down": (0.0, 1.0), "Left": (-1.0, 0.0), "Right": (1.0, 0.0)}
"""Image coordinates (x = column, y = row, downwards) of the grid worlds' move actions."""
_ANNOTATE_CELLS = 100  # write each cell's value when the grid has at most this many cells
_NUMBER_STEPS = 40  # number the path's steps when it has at most this many
_PATH = "tab:red"


class RewardFigure:
    """``reward.png``: R and R̂ per cell side by side, with π̂ drawn on both.

    Made once per MDP and updated for each participant: building a figure's axes, ticks and
    colour bars is most of matplotlib's time, and only R̂, π̂ and the title change. The figure
    is matplotlib's object-oriented kind on the Agg canvas, outside pyplot, so nothing global
    (the backend, pyplot's figure list) is touched. Not for use by two threads at once.
    """

    def __init__(self, mdp: TabularMDP) -> None:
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
        self.true_cells = per_cell(values=arrival_true_reward(mdp), cell_of_state=self.cell_of_state, shape=self.shape)
        """[rows, cols] R per cell (NaN where no state is)."""
        self._moves = np.array([_DIRECTIONS.get(name, (0.0, 0.0)) for name in mdp.action_names])
        """[A, 2] the image-coordinate step of each action (0, 0: Stay or not a move)."""
        self._figure: Figure | None = None  # built on first render
        self._policy_artists: list[Any] = []

    @staticmethod
    def applies_to(mdp: TabularMDP) -> bool:
        return mdp.cells is not None and mdp.grid_shape is not None

    def render(self, evaluation: Evaluation) -> bytes:
        """PNG bytes of the figure for one participant."""
        figure = self._build() if self._figure is None else self._figure
        learned = per_cell(
            values=np.asarray(evaluation.learned_reward, dtype=np.float64),
            cell_of_state=self.cell_of_state,
            shape=self.shape,
        )
        self._learned_image.set_data(np.ma.masked_invalid(learned))
        self._learned_image.set_clim(*_colour_range(learned))  # the colour bar follows
        for text, value in zip(self._learned_texts, learned.ravel()):
            text.set_text(f"{value:.3g}" if np.isfinite(value) else "")
        self._title.set_text(
            f"{evaluation.participant}: α = {evaluation.alpha:.3f}, β = {evaluation.beta:.3f}, "
            f"{evaluation.verdict} ({evaluation.preference_case})"
        )
        for artist in self._policy_artists:
            artist.remove()
        self._policy_artists = []
        for ax in self._axes:
            if self.one_state_per_cell:
                self._draw_arrows(ax, evaluation.learned_policy)
            else:
                self._draw_path(ax, evaluation.learned_policy)
        buffer = io.BytesIO()
        figure.savefig(buffer, format="png")
        return buffer.getvalue()

    def _build(self) -> Figure:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        rows, cols = self.shape
        side = min(7.0, max(3.2, 0.45 * max(rows, cols) + 1.6))
        width, height = 2 * side + 1.6, 0.85 * side + 1.5
        figure = Figure(figsize=(width, height), dpi=100)
        FigureCanvasAgg(figure)
        axes = figure.subplots(1, 2)
        # A fixed layout (margins in inches): matplotlib's layout engines measure every text
        # on each draw, doubling the time.
        figure.subplots_adjust(
            left=0.6 / width, right=1 - 0.2 / width, bottom=0.8 / height, top=1 - 0.85 / height, wspace=0.25
        )
        how = "the cell's state" if self.one_state_per_cell else "mean over the cell's states"
        self._draw_cells(figure, axes[0], self.true_cells, f"$R$ (true): expected reward on arrival\n({how})")
        self._learned_image, self._learned_texts = self._draw_cells(
            figure, axes[1], np.full(self.shape, np.nan), f"$\\hat{{R}}$ (learned) on arrival\n({how})"
        )
        policy = "action at $t = 0$ in each cell" if self.one_state_per_cell else "most likely path from the start"
        figure.text(0.5, 0.08 / height, f"red: $\\hat{{\\pi}}$, {policy}", ha="center", va="bottom", fontsize=9)
        # Plain text: mathtext is parsed anew for every new string, a quarter of the time.
        self._title = figure.suptitle("", fontsize=10)
        self._figure, self._axes, self._policy_artists = figure, axes, []
        if self.one_state_per_cell:
            x, y = self.cells[:, 1], self.cells[:, 0]
            zeros = np.zeros(self.mdp.n_states)
            self._quivers = [
                ax.quiver(
                    x, y, zeros, zeros, angles="xy", scale_units="xy", scale=1, pivot="mid", color=_PATH, width=0.006
                )
                for ax in axes
            ]
            self._stay_marks = [ax.plot([], [], "o", color=_PATH, markersize=3, linestyle="none")[0] for ax in axes]
        return figure

    def _draw_cells(self, figure, ax, values: np.ndarray, title: str):
        """One panel: the per-cell values as an image with its colour bar and, on small grids,
        each value written in its cell. Returns the image and the texts (row-major)."""
        from matplotlib import colormaps, patheffects

        rows, cols = values.shape
        cmap = colormaps["viridis"].with_extremes(bad="0.85")  # cells with no state (walls) in light grey
        image = ax.imshow(np.ma.masked_invalid(values), cmap=cmap, interpolation="nearest")
        image.set_clim(*_colour_range(values))
        figure.colorbar(image, ax=ax, shrink=0.8)
        ax.set_title(title, fontsize=9)
        ax.set_xlabel("column")
        ax.set_ylabel("row")
        if cols <= 20:
            ax.set_xticks(range(cols))
        if rows <= 20:
            ax.set_yticks(range(rows))
        texts = []
        if rows * cols <= _ANNOTATE_CELLS:
            outline = [patheffects.withStroke(linewidth=2, foreground="black")]
            for (r, c), v in np.ndenumerate(values):
                label = f"{v:.3g}" if np.isfinite(v) else ""
                texts.append(
                    ax.text(
                        c, r + 0.32, label, ha="center", va="center", fontsize=7, color="white", path_effects=outline
                    )
                )
        return image, texts

    def _draw_arrows(self, ax, policy: np.ndarray) -> None:
        """One state per cell: an arrow per cell for π̂'s action at t = 0, a dot for Stay."""
        moves = self._moves[np.asarray(policy)[0].astype(np.intp)]  # [S, 2], one lookup per state
        index = list(self._axes).index(ax)
        self._quivers[index].set_UVC(0.6 * moves[:, 0], 0.6 * moves[:, 1])
        still = ~moves.any(axis=1)
        self._stay_marks[index].set_data(self.cells[still, 1], self.cells[still, 0])

    def _draw_path(self, ax, policy: np.ndarray) -> None:
        """Several states per cell: the path π̂ takes from the start, step by step."""
        from matplotlib.patches import FancyArrowPatch

        from prefeval.planning import policy_path

        states, _ = policy_path(mdp=self.mdp, actions=np.asarray(policy))
        cells = self.cells[states]
        stays = np.all(cells[1:] == cells[:-1], axis=1)  # per step: the agent stayed in its cell
        x, y = cells[:, 1].astype(float), cells[:, 0].astype(float)
        added = ax.plot(
            x[0], y[0], "o", markersize=14, markerfacecolor="none", markeredgecolor=_PATH, markeredgewidth=2
        )
        numbered = len(states) - 1 <= _NUMBER_STEPS
        stayed: dict[tuple[float, float], list[str]] = {}  # cell → the steps spent in it
        for t in range(len(states) - 1):
            if stays[t]:  # the agent stayed in its cell (Stay, a wall, or a change of state in place)
                stayed.setdefault((x[t], y[t]), []).append(str(t + 1))
                continue
            # Curved arrows, so that going there and back draws two distinct arcs.
            added.append(
                ax.add_patch(
                    FancyArrowPatch(
                        (x[t], y[t]),
                        (x[t + 1], y[t + 1]),
                        connectionstyle="arc3,rad=0.25",
                        arrowstyle="-|>",
                        mutation_scale=12,
                        color=_PATH,
                        linewidth=1.8,
                    )
                )
            )
            if numbered:
                # The arc bulges to the left of the direction of travel on screen (rows run
                # downwards); the label sits on it.
                nx, ny = (y[t + 1] - y[t]), -(x[t + 1] - x[t])
                norm = math.hypot(nx, ny) or 1.0
                mx, my = (x[t] + x[t + 1]) / 2 - 0.22 * nx / norm, (y[t] + y[t + 1]) / 2 - 0.22 * ny / norm
                added.append(
                    ax.text(
                        mx,
                        my,
                        str(t + 1),
                        color="white",
                        fontsize=8,
                        ha="center",
                        va="center",
                        bbox=dict(boxstyle="circle,pad=0.15", fc=_PATH, ec="none"),
                    )
                )
        for (cx, cy), steps in stayed.items():
            added += ax.plot(
                cx, cy, "s", markersize=8, markerfacecolor="none", markeredgecolor=_PATH, markeredgewidth=1.5
            )
            if numbered:
                added.append(
                    ax.text(
                        cx + 0.12,
                        cy - 0.3,
                        "stay " + ",".join(steps),
                        color="white",
                        fontsize=7,
                        ha="left",
                        va="center",
                        bbox=dict(boxstyle="round,pad=0.15", fc=_PATH, ec="none"),
                    )
                )
        self._policy_artists += added


def _colour_range(values: np.ndarray) -> tuple[float, float]:
    finite = values[np.isfinite(values)]
    if finite.size == 0:
        return 0.0, 1.0
    low, high = float(finite.min()), float(finite.max())
    return (low - 0.5, high + 0.5) if high - low < 1e-12 else (low, high)


def arrival_true_reward(mdp: TabularMDP) -> np.ndarray:
    """[S] the expected true reward of arriving in each state from another state.

    R(s, a, s') averaged over every transition into s', weighted by its probability. Moves
    that stay in place (Stay, a wall) are left out where a state has other arrivals: their
    cost belongs to the action, not to the state (the coin world's stay penalty), and mixing
    it in would blur the coin and goal values the figure is for.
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


def per_cell(*, values: np.ndarray, cell_of_state: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """[rows, cols] the mean over each cell's states of a per-state value (NaN: no state there)."""
    n_cells = shape[0] * shape[1]
    finite = np.isfinite(values)
    count = np.bincount(cell_of_state[finite], minlength=n_cells)
    total = np.bincount(cell_of_state[finite], weights=values[finite], minlength=n_cells)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, total / np.maximum(count, 1), np.nan).reshape(shape)


def write_figure(folder: Path, *, figure: RewardFigure, evaluation: Evaluation) -> str | None:
    """Write ``reward.png`` of one participant into ``folder``; on failure write nothing and
    return the reason, on one line with passwords hidden (the run is tagged with it)."""
    try:
        (folder / FIGURE_NAME).write_bytes(figure.render(evaluation))
    except Exception as exc:  # a plotting bug must not keep the run from being logged, ever
        logger.warning("%s of participant %r not drawn", FIGURE_NAME, evaluation.participant, exc_info=True)
        return hide_passwords(" ".join(f"{type(exc).__name__}: {exc}".split()))[:MAX_REASON_LENGTH]
    return None
