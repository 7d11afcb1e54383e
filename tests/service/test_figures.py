"""service.render.figures on the thesis sample: the reward figure, its pieces, and a figure that fails."""

from __future__ import annotations

import io
import json
import struct
import subprocess
import sys

import numpy as np
import pytest

from prefeval.demonstrations import (
    RawDemonstrationSet,
    parse_demonstration_sets,
    read_demonstration_file,
    resolve_batch,
)
from prefeval.environments import build_environment, load_environment, load_spec
from prefeval.evaluation import EvaluationConfig, evaluate
from prefeval.planning import policy_path
from service.render.figures import (
    HEIGHT_PX,
    WIDTH_PX,
    RewardFigure,
    arrival_true_reward,
    draw_figure,
    per_cell,
)
from service.store.resolved import decode_resolved, encode_resolved
from tests.samples import ROOT, THESIS

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def thesis():
    mdp = load_environment(THESIS / "environment.yaml")
    sets = resolve_batch(mdp=mdp, raw_sets=read_demonstration_file(THESIS / "participants.jsonl"), pad_with_stay=False)
    return mdp, evaluate(mdp=mdp, demonstrations=sets, config=EvaluationConfig())


def png_size(png: bytes) -> tuple[int, int]:
    """(width, height) from the PNG's IHDR chunk, the first after the signature."""
    assert png.startswith(PNG_SIGNATURE) and png[12:16] == b"IHDR"
    return struct.unpack(">II", png[16:24])


def test_the_thesis_figure_is_a_png_of_the_expected_size(thesis):
    """900 x 500 pixels whatever the grid: about the size MLflow shows an image at."""
    mdp, evaluations = thesis
    figure = RewardFigure(mdp)
    assert RewardFigure.applies_to(mdp) and not figure.one_state_per_cell  # coins taken: many states a cell
    pngs = [figure.render(e) for e in evaluations]
    assert [png_size(png) for png in pngs] == [(WIDTH_PX, HEIGHT_PX)] * len(evaluations)
    assert len(set(pngs)) == len(pngs)  # each participant's R̂ and path, not the first one's again
    assert all(len(png) > 10_000 for png in pngs)


def test_the_task_map_shows_the_coin_values_the_base_and_the_walls(thesis):
    """R as the task defines it: 25 on each quarter, 10 on the dime, 5 on the nickel, the
    terminal reward on the base, walls where the map has '#'; letters from the coin types."""
    mdp, evaluations = thesis
    spec = load_spec(THESIS / "environment.yaml")
    figure = RewardFigure(mdp)
    figure.render(evaluations[0])
    drawn = figure.drawn["true_cells"]
    for r, line in enumerate(spec["grid"]):
        for c, ch in enumerate(line):
            if ch == "#":
                assert np.isnan(drawn[r, c]) and figure.task.letters[r][c] == ""
            elif ch == "B":
                assert drawn[r, c] == spec["terminal_reward"] and figure.task.letters[r][c] == "B"
            else:
                coin = spec["coins"][ch]
                assert drawn[r, c] == coin["value"]
                assert figure.task.letters[r][c] == coin["name"][0].upper()
    labels = {text for _, _, text in figure._task_values.items}
    assert {"Q  +25", "D  +10", "N  +5", "B  +100"} <= labels
    assert "Stay or a wall: −1" in figure.task.note and "+100 when the task is done" in figure.task.note


def test_the_paths_drawn_are_the_demonstration_and_both_policies(thesis):
    """π* from the evaluation's optimal actions, π̂ from its learned policy, the demonstration
    from the trajectories given, each cell by cell from the base; steps numbered."""
    mdp, evaluations = thesis
    sets = resolve_batch(mdp=mdp, raw_sets=read_demonstration_file(THESIS / "participants.jsonl"), pad_with_stay=False)
    figure = RewardFigure(mdp)
    moves = {"Up": (-1, 0), "Down": (1, 0), "Left": (0, -1), "Right": (0, 1), "Stay": (0, 0)}

    def walk(actions):
        cell, cells = (1, 1), [(1, 1)]
        for name in actions:
            cell = (cell[0] + moves[name][0], cell[1] + moves[name][1])
            cells.append(cell)
        return cells

    raw = [json.loads(line) for line in (THESIS / "participants.jsonl").read_text().splitlines()]
    for evaluation, demo, participant in zip(evaluations, sets, raw):
        figure.render(evaluation, demonstrations=demo.trajectories)
        paths = figure.drawn["paths"]
        assert paths["demonstration"] == [walk(participant["trajectories"][0]["actions"])]
        assert paths["optimal"] == [walk(evaluation.optimal_actions)]
        assert paths["learned"] == [walk(evaluation.learned_actions)]
        pool = figure._path_artists["learned"][0]
        moved = sum(a != b for a, b in zip(paths["learned"][0], paths["learned"][0][1:]))
        assert len(pool["heads"].get_paths()) == moved  # an arrowhead per move
        assert len(pool["numbers"].items) == moved  # a number per move; stays are labelled apart
    kept = decode_resolved(  # the form the submit stores on the set's row
        encode_resolved(sets[0]), raw=RawDemonstrationSet.from_json(raw[0]), n_states=mdp.n_states,
        n_actions=mdp.n_actions,
    )
    figure.render(evaluations[0], demonstrations=kept.trajectories)
    assert figure.drawn["paths"]["demonstration"] == [walk(raw[0]["trajectories"][0]["actions"])]
    figure.render(evaluations[1], demonstrations=sets[1].trajectories)  # P02 stays twice at the base
    stays = {text for *_, text in figure._path_artists["demonstration"][0]["stay_texts"].items}
    assert stays == {"stay 3,4"}


def test_the_png_decodes_to_the_canvas_pixels(thesis):
    """The PNG is written by hand (for speed): PIL reads it back pixel for pixel."""
    from PIL import Image

    mdp, evaluations = thesis
    figure = RewardFigure(mdp)
    png = figure.render(evaluations[0])
    decoded = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))
    assert np.array_equal(decoded, np.asarray(figure._canvas.buffer_rgba())[..., :3])


def test_a_figure_is_made_once_per_mdp_and_renders_cheaply_after(thesis):
    mdp, evaluations = thesis
    figure = RewardFigure.for_mdp(mdp)
    assert RewardFigure.for_mdp(mdp) is figure
    first = figure.render(evaluations[0])
    assert figure.render(evaluations[0]) == first  # the kept pixels restored, nothing left from before
    figure.render(evaluations[1])
    assert figure.render(evaluations[0]) == first


def test_true_reward_on_arrival_per_cell(thesis):
    """Arriving on a coin pays its value, on the base at the end the terminal reward; the stay
    penalty belongs to the action and is left out."""
    mdp, _ = thesis
    reward = arrival_true_reward(mdp)
    rows, cols = mdp.grid_shape
    cell = mdp.cells[:, 0] * cols + mdp.cells[:, 1]
    best = {tuple(mdp.cells[s]): v for s, v in zip(range(mdp.n_states), reward) if v == reward[cell == cell[s]].max()}
    spec = load_spec(THESIS / "environment.yaml")
    values = {letter: coin["value"] for letter, coin in spec["coins"].items()}
    for r, line in enumerate(spec["grid"]):
        for c, ch in enumerate(line):
            if ch in values:
                assert best[(r, c)] == pytest.approx(values[ch])
            elif ch == "B":
                assert best[(r, c)] == pytest.approx(spec["terminal_reward"])
    # No stay penalty in any state's arrival reward, but the start's: it is never arrived at
    # from another state, so its stays are all it has.
    start = int(np.argmax(mdp.start))
    assert reward[start] == pytest.approx(spec["stay_penalty"])
    assert np.delete(reward, start).min() >= 0
    grid = per_cell(values=reward, cell_of_state=cell, shape=(rows, cols))
    assert np.isnan(grid[0, 0]) and np.isfinite(grid[1, 1])  # a wall has no state


def test_the_path_follows_the_learned_actions(thesis):
    """The drawn path is the one prefeval.planning.action_sequence names, cell by cell."""
    mdp, evaluations = thesis
    moves = {"Up": (-1, 0), "Down": (1, 0), "Left": (0, -1), "Right": (0, 1), "Stay": (0, 0)}
    for e in evaluations:
        states, _ = policy_path(mdp=mdp, actions=np.asarray(e.learned_policy))
        cell = tuple(mdp.cells[states[0]])
        expected = [cell]
        for name in e.learned_actions:
            cell = (cell[0] + moves[name][0], cell[1] + moves[name][1])
            expected.append(cell)
        assert [tuple(mdp.cells[s]) for s in states] == expected


def test_a_stationary_path_stops_where_it_loops():
    """Without a horizon the path ends at the first state it comes back to."""
    spec = {
        "kind": "tabular", "n_states": 3, "actions": ["go"], "discount": 0.9, "start": 0,
        "transitions": [[0, "go", 1, 1.0, 0.0], [1, "go", 2, 1.0, 0.0], [2, "go", 1, 1.0, 1.0]],
    }
    mdp = build_environment(spec)
    assert not mdp.finite_horizon
    assert policy_path(mdp=mdp, actions=np.zeros((1, 3), dtype=np.int8))[0] == [0, 1, 2, 1]


def test_one_state_per_cell_figure():
    """objectworld: R per cell is r(s') on arrival, exactly the state's reward; π̂'s path from the start."""
    mdp = build_environment({"kind": "objectworld", "size": 6, "seed": 0})
    trajectory = {"start": [0, 0], "cells": [[0, 1], [0, 2], [1, 2]]}
    raw = parse_demonstration_sets([{"participant": "O1", "trajectories": [trajectory]}])
    demo = resolve_batch(mdp=mdp, raw_sets=raw)[0]
    config = EvaluationConfig.from_dict({"irl": {"iterations": 2}, "score": "normalized"})
    (evaluation,) = evaluate(mdp=mdp, demonstrations=[demo], config=config)
    figure = RewardFigure(mdp)
    assert figure.one_state_per_cell
    first = figure.render(evaluation, demonstrations=demo.trajectories)
    assert png_size(first) == (WIDTH_PX, HEIGHT_PX)
    state_reward = mdp.rewards[:, 0, :].max(axis=1)  # R(s, a, s') = r(s'): one value per arrival cell
    rows, cols = mdp.grid_shape
    expected = np.full(rows * cols, np.nan)
    target = mdp.successors[:, 0]
    expected[mdp.cells[target, 0] * cols + mdp.cells[target, 1]] = mdp.rewards[np.arange(mdp.n_states), 0, 0]
    drawn = figure.drawn["true_cells"].ravel()
    assert np.allclose(drawn, per_cell(values=arrival_true_reward(mdp), cell_of_state=figure.cell_of_state,
                                       shape=(rows, cols)).ravel())
    assert state_reward.shape == (mdp.n_states,)
    assert figure.drawn["paths"]["demonstration"] == [[(0, 0), (0, 1), (0, 2), (1, 2)]]
    assert figure.drawn["paths"]["learned"][0][0] == (0, 0)


def test_a_figure_that_fails_is_reported_not_raised(thesis, monkeypatch):
    """The reason comes back on one line with the password of any URL in it hidden, and no
    reward.png."""
    mdp, evaluations = thesis
    figure = RewardFigure(mdp)

    def broken(self, evaluation):
        raise OSError("cannot read font cache\nfrom http://lab:hunter2@fonts.example.org/cache")

    monkeypatch.setattr(RewardFigure, "render", broken)
    png, reason = draw_figure(figure, evaluation=evaluations[0])
    assert png is None and reason is not None and reason.startswith("OSError: cannot read font cache")
    assert "\n" not in reason and "hunter2" not in reason and "fonts.example.org" in reason


def test_importing_figures_does_not_import_matplotlib():
    code = "import sys, service.render.figures; assert 'matplotlib' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], cwd=ROOT, check=True, timeout=60)


@pytest.mark.parametrize("reward_inputs", ["state_action", "transition"])
def test_a_reward_on_actions_is_drawn_as_each_states_mean_over_actions(thesis, reward_inputs):
    """R̂(s, a) (and r(s, a, s′) by its expectation) per cell: the highest over the cell's live
    states of the mean over actions, computed here state by state; the note says so."""
    import dataclasses

    mdp, evaluations = thesis
    shape = (mdp.n_states, mdp.n_actions) if reward_inputs == "state_action" else mdp.probabilities.shape
    reward = np.random.default_rng(0).normal(size=shape)
    evaluation = dataclasses.replace(evaluations[0], learned_reward=reward, reward_inputs=reward_inputs)
    figure = RewardFigure(mdp)
    assert png_size(figure.render(evaluation)) == (WIDTH_PX, HEIGHT_PX)
    expected = np.full(mdp.grid_shape, -np.inf)
    for s in np.flatnonzero(~mdp.terminal):
        per_action = reward[s] if reward.ndim == 2 else [mdp.probabilities[s, a] @ reward[s, a] for a in range(5)]
        r, c = mdp.cells[s]
        expected[r, c] = max(expected[r, c], float(np.mean(per_action)))
    expected[np.isinf(expected)] = np.nan
    assert np.allclose(figure.drawn["learned_cells"], expected, equal_nan=True)
    assert any("mean over actions" in text for *_, text in figure._note.items)


def test_the_alpha_strip_shades_only_the_adaptable_band():
    """β ≤ α ≤ 1 is adaptable; an α over 1 (undefined) lies outside the shading."""
    from service.render.study_figures import alpha_strip, strip_groups

    participants = [
        {"participant": "a", "alpha": 1.3, "verdict": "undefined", "batch": "b"},
        {"participant": "b", "alpha": 0.9, "verdict": "adaptable", "batch": "b"},
        {"participant": "c", "alpha": 0.1, "verdict": "unadaptable", "batch": "b"},
    ]
    figure = alpha_strip(strip_groups(participants), beta=0.6)
    (band,) = [p for p in figure.axes[0].patches if p.get_label().startswith("adaptable region")]
    corners = band.get_path().transformed(band.get_patch_transform()).vertices
    low, high = sorted({round(float(y), 9) for _, y in corners})
    assert (low, high) == (0.6, 1.0)
