"""MLflow tracking: one experiment per study, a parent run per batch, one nested run per
participant evaluation (docs/design.md, Runtime).

The SQL database is the source of truth; MLflow is a copy for study-level analysis, written
after the SQL commit and retried later when the tracking server is down. So every call here
either succeeds or raises ``TrackingUnavailable``, fast, and a retry never duplicates data:

    experiment_id           get or create the study's experiment (name = the study)
    batch_run               the batch's parent run, created once
    create_evaluation_runs  one nested run per evaluation; the caller stores the run ids in SQL
                            before logging, so a crash never makes two runs for one evaluation
    log_evaluation_runs     params, metrics, tags and artifacts (figure included) of each run,
                            in a few ``log_batch`` calls; a run already logged is left alone

MLflow and matplotlib are imported on first use, so ``import service.tracking`` stays cheap.
"""

from __future__ import annotations

import io
import json
import logging
import math
import os
import re
import tempfile
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterator

import numpy as np

from service.errors import TrackingUnavailable
from service.settings import hide_passwords

if TYPE_CHECKING:
    from prefeval.evaluation import Evaluation
    from prefeval.mdp import TabularMDP

STUDY_TAG = "prefeval.study"
BATCH_TAG = "prefeval.batch_id"
EVALUATION_TAG = "prefeval.evaluation_id"
N_SETS_TAG = "prefeval.n_sets"
FIGURE_ERROR_TAG = "prefeval.figure_error"
PARENT_TAG = "mlflow.parentRunId"  # MLflow's own key: the UI nests the run under its parent

SCALAR_METRICS = (
    "beta", "optimal_return", "least_ideal_return", "learned_return", "evd", "iterations", "optimality_gap", "alpha",
)
"""Logged after the training curve, ``alpha`` last: a run that has ``alpha`` has every metric."""
CURVE_METRICS = ("loss", "visitation_gap")
"""Step metrics, one value per IRL iteration (step = iteration, from 1)."""
DONE_METRIC = "alpha"

MAX_PARAM_LENGTH = 6000  # MLflow's limit on a param value; longer metadata is cut, not refused
_BAD_KEY_CHARACTERS = re.compile(r"[^/\w.\- :]")  # MLflow accepts only these in param names
_SEARCH_PAGE = 1000

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class RunInput:
    """What one participant's run is made of."""

    evaluation: Evaluation
    """The participant's evaluation."""
    evaluation_id: int
    """prefeval's SQL id, tagged on the run as ``prefeval.evaluation_id``."""
    environment_hash: str
    config: dict
    """``EvaluationConfig.to_dict()``; logged flattened as params (``irl.learning_rate``, ``solver``, ...)."""
    batch_id: str


class Tracker:
    """The MLflow side of prefeval, on one tracking URI (a server or a local store)."""

    def __init__(self, *, tracking_uri: str, timeout_seconds: float = 10.0) -> None:
        if not timeout_seconds > 0:
            raise ValueError(f"timeout_seconds must be positive, got {timeout_seconds!r}")
        self.tracking_uri = tracking_uri
        self.timeout_seconds = float(timeout_seconds)
        _configure_http(self.timeout_seconds)
        mlflow = _import_mlflow()
        self._errors = _tracking_errors()
        with self._guard("open the tracking store"):
            self._client = mlflow.MlflowClient(tracking_uri=tracking_uri)

    # -- public calls ---------------------------------------------------------------------------
    def check(self) -> None:
        """A cheap reachability probe (one request); raises TrackingUnavailable."""
        with self._guard("be reached"):
            self._client.search_experiments(max_results=1)

    def experiment_id(self, *, study: str) -> str:
        """The study's experiment (named after the study, tagged ``prefeval.study``), made if new."""
        from mlflow.exceptions import MlflowException

        with self._guard(f"get or create the experiment of study {study!r}"):
            experiment = self._client.get_experiment_by_name(study)
            if experiment is None:
                try:
                    return self._client.create_experiment(study, tags={STUDY_TAG: study})
                except MlflowException as exc:
                    if exc.error_code != "RESOURCE_ALREADY_EXISTS":
                        raise
                    experiment = self._client.get_experiment_by_name(study)  # another worker won the race
                    if experiment is None:
                        raise
            if experiment.lifecycle_stage == "deleted":
                # Runs cannot be created in a deleted experiment, and the study still has results.
                self._client.restore_experiment(experiment.experiment_id)
            if experiment.tags.get(STUDY_TAG) != study:
                self._client.set_experiment_tag(experiment.experiment_id, STUDY_TAG, study)
            return experiment.experiment_id

    def batch_run(
        self, *, experiment_id: str, batch_id: str, study: str, n_sets: int, run_id: str | None = None
    ) -> str:
        """The parent run of a batch: created when ``run_id`` is None, else ``run_id`` as is."""
        if run_id is not None:
            return run_id
        with self._guard(f"create the run of batch {batch_id}"):
            tags = {BATCH_TAG: batch_id, STUDY_TAG: study, N_SETS_TAG: str(n_sets)}
            run = self._client.create_run(experiment_id, run_name=f"batch {batch_id[:8]}", tags=tags)
            # The parent only groups its children, and a batch is logged chunk by chunk with no
            # call at its end; closed now, it never shows as running forever in the UI.
            self._client.set_terminated(run.info.run_id, status="FINISHED")
            return run.info.run_id

    def create_evaluation_runs(self, *, experiment_id: str, parent_run_id: str, items: list[RunInput]) -> list[str]:
        """One nested run per item, in order. A child of the parent that already carries an
        item's ``prefeval.evaluation_id`` (made by an attempt that crashed before the caller
        stored its id) is reused instead of made twice."""
        if not items:
            return []
        with self._guard(f"create the runs of batch run {parent_run_id}"):
            existing = self._children(experiment_id=experiment_id, parent_run_id=parent_run_id)
            run_ids = []
            for item in items:
                run_id = existing.get(str(item.evaluation_id))
                if run_id is None:
                    participant = item.evaluation.participant
                    tags = {
                        PARENT_TAG: parent_run_id,
                        "participant": participant,
                        EVALUATION_TAG: str(item.evaluation_id),
                        BATCH_TAG: item.batch_id,
                    }
                    run_id = self._client.create_run(experiment_id, run_name=participant, tags=tags).info.run_id
                run_ids.append(run_id)
            return run_ids

    def log_evaluation_runs(self, *, runs: list[tuple[str, RunInput]], mdp: TabularMDP) -> None:
        """Log each run's params, metrics, tags and artifacts, then mark it FINISHED.

        Per run: one ``get_run`` (what a previous attempt already logged), one ``log_batch``
        (params, tags and every metric; MLflow splits it past 1000 values), one
        ``log_artifacts`` and one ``set_terminated``. A retry re-sends params, tags and
        artifacts (the same values, harmless) but never a metric value already there.
        """
        if not runs:
            return
        figure = RewardFigure(mdp) if RewardFigure.applies_to(mdp) else None
        for run_id, item in runs:
            with self._guard(f"log run {run_id} of participant {item.evaluation.participant!r}"):
                self._log_run(run_id, item, figure)

    # -- internals ------------------------------------------------------------------------------
    def _log_run(self, run_id: str, item: RunInput, figure: RewardFigure | None) -> None:
        from mlflow.entities import Metric, Param, RunTag

        run = self._client.get_run(run_id)
        logged = run.data.metrics
        if run.info.status == "FINISHED" and DONE_METRIC in logged:
            return  # a previous attempt finished this run
        evaluation = item.evaluation
        params = [Param(k, v) for k, v in run_params(item).items()]
        tags = [RunTag(k, v) for k, v in run_tags(evaluation).items()]
        metrics = []
        if DONE_METRIC not in logged:
            now = int(time.time() * 1000)
            done_steps = {key: self._logged_steps(run_id, key) if key in logged else set() for key in CURVE_METRICS}
            curve = evaluation.training_curve
            for key, values in (("loss", curve.loss), ("visitation_gap", curve.visitation_gap)):
                metrics += [
                    Metric(key, float(v), now, step)
                    for step, v in enumerate(values, start=1)
                    if step not in done_steps[key]
                ]
            # One value each: one already there came from the same evaluation (MLflow may have
            # split the batch between them).
            metrics += [Metric(k, v, now, 0) for k, v in run_metrics(evaluation).items() if k not in logged]
        with tempfile.TemporaryDirectory(prefix="prefeval-run-") as folder:
            problem = write_artifacts(Path(folder), evaluation=evaluation, figure=figure)
            if problem:
                tags.append(RunTag(FIGURE_ERROR_TAG, problem))
            self._client.log_batch(run_id, metrics=metrics, params=params, tags=tags)
            self._client.log_artifacts(run_id, folder)
        self._client.set_terminated(run_id, status="FINISHED")

    def _logged_steps(self, run_id: str, key: str) -> set[int]:
        return {m.step for m in self._client.get_metric_history(run_id, key)}

    def _children(self, *, experiment_id: str, parent_run_id: str) -> dict[str, str]:
        """{prefeval.evaluation_id: run id} of the parent's live child runs."""
        children: dict[str, str] = {}
        token = None
        while True:
            page = self._client.search_runs(
                [experiment_id],
                filter_string=f"tags.`{PARENT_TAG}` = '{parent_run_id}'",
                max_results=_SEARCH_PAGE,
                page_token=token,
            )
            for run in page:
                evaluation_id = run.data.tags.get(EVALUATION_TAG)
                if evaluation_id is not None:
                    children.setdefault(evaluation_id, run.info.run_id)
            token = page.token
            if not token:
                return children

    @contextmanager
    def _guard(self, what: str) -> Iterator[None]:
        """MLflow, HTTP, database and file errors become one-line TrackingUnavailable."""
        try:
            yield
        except TrackingUnavailable:
            raise
        except self._errors as exc:
            raise TrackingUnavailable(
                _one_line(f"MLflow tracking at {self.tracking_uri} could not {what}: {str(exc) or type(exc).__name__}")
            ) from exc


# -- what a run holds ----------------------------------------------------------------------------
def run_params(item: RunInput) -> dict[str, str]:
    """The flattened config, the environment hash, the participant and ``metadata.<key>``."""
    params: dict[str, str] = {}

    def put(key: str, value: Any) -> None:
        key = _BAD_KEY_CHARACTERS.sub("_", key)[:250]
        params.setdefault(key, _param_value(value))  # a key made equal by the clean-up keeps the first

    for key, value in flatten(item.config).items():
        put(key, value)
    put("environment_hash", item.environment_hash)
    put("participant", item.evaluation.participant)
    for key, value in flatten(item.evaluation.metadata, prefix="metadata.").items():
        put(key, value)
    return params


def run_metrics(evaluation: Evaluation) -> dict[str, float]:
    """The scalar figures, the tie analysis as counts (all of it is in evaluation.json) and a
    range as its two ends; ``alpha`` last."""
    out = {key: float(getattr(evaluation, key)) for key in SCALAR_METRICS if key != DONE_METRIC}
    out["tie_preferences_count"] = float(len(evaluation.tie_preferences))
    out["new_ties_count"] = float(len(evaluation.new_ties))
    for key in ("alpha_range", "beta_range"):
        value = getattr(evaluation, key)
        if value is not None:
            out[f"{key}_min"], out[f"{key}_max"] = float(value[0]), float(value[1])
    out[DONE_METRIC] = float(getattr(evaluation, DONE_METRIC))
    return out


def run_tags(evaluation: Evaluation) -> dict[str, str]:
    tags = {
        "participant": evaluation.participant,
        "verdict": evaluation.verdict,
        "preference_case": evaluation.preference_case,
        "converged": str(evaluation.converged).lower(),
    }
    if evaluation.verdict_reason:
        tags["verdict_reason"] = evaluation.verdict_reason
    if evaluation.robust_verdict:
        tags["robust_verdict"] = evaluation.robust_verdict
    return tags


def flatten(data: dict[str, Any], *, prefix: str = "") -> dict[str, Any]:
    """``{"irl": {"learning_rate": 0.01}}`` → ``{"irl.learning_rate": 0.01}``; lists stay values."""
    out: dict[str, Any] = {}
    for key, value in data.items():
        if isinstance(value, dict) and value:
            out.update(flatten(value, prefix=f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def _param_value(value: Any) -> str:
    text = value if isinstance(value, str) else json.dumps(value, default=str)  # None → null, [32, 32]
    return text[:MAX_PARAM_LENGTH]


def write_artifacts(folder: Path, *, evaluation: Evaluation, figure: RewardFigure | None) -> str | None:
    """learned_reward.npy [S], learned_policy.npy [T, S], evaluation.json, and reward.png on
    grids. A figure that fails is left out, so that the run still gets its figures and
    arrays, and the reason is returned (the run is tagged with it)."""
    np.save(folder / "learned_reward.npy", np.asarray(evaluation.learned_reward))
    np.save(folder / "learned_policy.npy", np.asarray(evaluation.learned_policy))
    (folder / "evaluation.json").write_text(json.dumps(evaluation.summary(), indent=1, default=str))
    if figure is None:
        return None
    try:
        (folder / "reward.png").write_bytes(figure.render(evaluation))
    except Exception as exc:  # a plotting bug must not keep the run from being logged, ever
        logger.warning("reward.png of participant %r not drawn", evaluation.participant, exc_info=True)
        return _one_line(f"{type(exc).__name__}: {exc}")[:MAX_PARAM_LENGTH]
    return None


# -- the reward figure ---------------------------------------------------------------------------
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
        rows, cols = mdp.grid_shape
        self.mdp = mdp
        self.shape = (rows, cols)
        self.cell_of_state = mdp.cells[:, 0].astype(np.int64) * cols + mdp.cells[:, 1].astype(np.int64)
        """[S] row * cols + col of each state."""
        self.one_state_per_cell = len(np.unique(self.cell_of_state)) == mdp.n_states
        self.true_cells = per_cell(values=arrival_true_reward(mdp), cell_of_state=self.cell_of_state, shape=self.shape)
        """[rows, cols] R per cell (NaN where no state is)."""
        self._figure = None  # built on first render

    @staticmethod
    def applies_to(mdp: TabularMDP) -> bool:
        return mdp.cells is not None and mdp.grid_shape is not None

    def render(self, evaluation: Evaluation) -> bytes:
        """PNG bytes of the figure for one participant."""
        if self._figure is None:
            self._build()
        learned = per_cell(
            values=np.asarray(evaluation.learned_reward, dtype=np.float64), cell_of_state=self.cell_of_state, shape=self.shape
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
        self._figure.savefig(buffer, format="png")
        return buffer.getvalue()

    def _build(self) -> None:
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
        figure.subplots_adjust(left=0.6 / width, right=1 - 0.2 / width, bottom=0.8 / height, top=1 - 0.85 / height, wspace=0.25)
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
            x, y = self.mdp.cells[:, 1], self.mdp.cells[:, 0]
            zeros = np.zeros(self.mdp.n_states)
            self._quivers = [
                ax.quiver(x, y, zeros, zeros, angles="xy", scale_units="xy", scale=1, pivot="mid", color=_PATH, width=0.006)
                for ax in axes
            ]
            self._stay_marks = [ax.plot([], [], "o", color=_PATH, markersize=3, linestyle="none")[0] for ax in axes]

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
                texts.append(ax.text(c, r + 0.32, label, ha="center", va="center", fontsize=7, color="white", path_effects=outline))
        return image, texts

    def _draw_arrows(self, ax, policy: np.ndarray) -> None:
        """One state per cell: an arrow per cell for π̂'s action at t = 0, a dot for Stay."""
        names = self.mdp.action_names
        moves = np.array([_DIRECTIONS.get(names[a], (0.0, 0.0)) for a in np.asarray(policy)[0]])
        index = list(self._axes).index(ax)
        self._quivers[index].set_UVC(0.6 * moves[:, 0], 0.6 * moves[:, 1])
        still = ~moves.any(axis=1)
        self._stay_marks[index].set_data(self.mdp.cells[still, 1], self.mdp.cells[still, 0])

    def _draw_path(self, ax, policy: np.ndarray) -> None:
        """Several states per cell: the path π̂ takes from the start, step by step."""
        from matplotlib.patches import FancyArrowPatch

        states, stays = learned_path(self.mdp, policy)
        cells = self.mdp.cells[states]
        x, y = cells[:, 1].astype(float), cells[:, 0].astype(float)
        added = ax.plot(x[0], y[0], "o", markersize=14, markerfacecolor="none", markeredgecolor=_PATH, markeredgewidth=2)
        numbered = len(states) - 1 <= _NUMBER_STEPS
        stayed: dict[tuple[float, float], list[str]] = {}  # cell → the steps spent in it
        for t in range(len(states) - 1):
            if stays[t]:  # the agent stayed in its cell (Stay, a wall, or a change of state in place)
                stayed.setdefault((x[t], y[t]), []).append(str(t + 1))
                continue
            # Curved arrows, so that going there and back draws two distinct arcs.
            added.append(ax.add_patch(FancyArrowPatch(
                (x[t], y[t]), (x[t + 1], y[t + 1]), connectionstyle="arc3,rad=0.25",
                arrowstyle="-|>", mutation_scale=12, color=_PATH, linewidth=1.8,
            )))
            if numbered:
                # The arc bulges to the left of the direction of travel on screen (rows run
                # downwards); the label sits on it.
                nx, ny = (y[t + 1] - y[t]), -(x[t + 1] - x[t])
                norm = math.hypot(nx, ny) or 1.0
                mx, my = (x[t] + x[t + 1]) / 2 - 0.22 * nx / norm, (y[t] + y[t + 1]) / 2 - 0.22 * ny / norm
                added.append(ax.text(mx, my, str(t + 1), color="white", fontsize=8, ha="center", va="center",
                                     bbox=dict(boxstyle="circle,pad=0.15", fc=_PATH, ec="none")))
        for (cx, cy), steps in stayed.items():
            added += ax.plot(cx, cy, "s", markersize=8, markerfacecolor="none", markeredgecolor=_PATH, markeredgewidth=1.5)
            if numbered:
                added.append(ax.text(cx + 0.12, cy - 0.3, "stay " + ",".join(steps), color="white", fontsize=7,
                                     ha="left", va="center", bbox=dict(boxstyle="round,pad=0.15", fc=_PATH, ec="none")))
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


def learned_path(mdp: TabularMDP, policy: np.ndarray) -> tuple[list[int], list[bool]]:
    """The states π̂ visits from the most likely start, taking the most likely successor each
    step, for the horizon (or until a terminal state); and, per step, whether the cell stayed
    the same."""
    policy = np.asarray(policy)
    steps = mdp.horizon if mdp.horizon is not None else mdp.grid_shape[0] * mdp.grid_shape[1]
    s = int(np.argmax(mdp.start))
    states, stays = [s], []
    for t in range(steps):
        if mdp.terminal[s]:
            break
        a = int(policy[min(t, len(policy) - 1), s])
        nxt = int(mdp.successors[s, int(np.argmax(mdp.probabilities[s, a]))])
        stays.append(bool(np.array_equal(mdp.cells[nxt], mdp.cells[s])))
        states.append(nxt)
        s = nxt
    return states, stays


# -- MLflow set-up -------------------------------------------------------------------------------
def _configure_http(timeout_seconds: float) -> None:
    """MLflow's HTTP client reads these on every request, process-wide. Its defaults (120 s a
    request, 7 retries with backoff) take minutes to notice a server that is down; prefeval
    retries tracking later on its own, so one attempt within the timeout is enough."""
    os.environ["MLFLOW_HTTP_REQUEST_TIMEOUT"] = str(max(1, math.ceil(timeout_seconds)))  # an int variable
    os.environ["MLFLOW_HTTP_REQUEST_MAX_RETRIES"] = "0"
    # Else set_terminated on a server fetches the run once more to print two "View run" lines
    # to stdout: a request per run and noise in a worker's log.
    os.environ.setdefault("MLFLOW_SUPPRESS_PRINTING_URL_TO_STDOUT", "true")


def _import_mlflow():
    # MLflow 3 starts a usage-telemetry client when imported, which calls out to the network;
    # off unless the deployment asks for it.
    os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")
    import mlflow

    return mlflow


def _tracking_errors() -> tuple[type[BaseException], ...]:
    from mlflow.exceptions import MlflowException

    errors: list[type[BaseException]] = [MlflowException, OSError]  # OSError: local artifact copies
    try:
        import requests

        errors.append(requests.RequestException)
    except ImportError:  # pragma: no cover - MLflow depends on requests
        pass
    try:
        import sqlalchemy.exc

        errors.append(sqlalchemy.exc.SQLAlchemyError)
    except ImportError:  # pragma: no cover
        pass
    return tuple(errors)


def _one_line(text: str, limit: int = 400) -> str:
    """A message on one line, passwords hidden; a long one keeps its head and its tail (where
    MLflow puts the cause)."""
    text = hide_passwords(" ".join(text.split()))
    if len(text) > limit:
        text = text[: limit - 100] + " … " + text[-97:]
    return text
