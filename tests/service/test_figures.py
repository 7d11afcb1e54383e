"""service.figures on the thesis sample: the reward figure, its pieces, and a figure that fails."""

from __future__ import annotations

import struct
import subprocess
import sys

import numpy as np
import pytest

from prefeval.demonstrations import parse_demonstration_sets, read_demonstration_file, resolve_batch
from prefeval.environments import build_environment, load_environment, load_spec
from prefeval.evaluation import EvaluationConfig, evaluate
from prefeval.planning import policy_path
from service.figures import FIGURE_NAME, RewardFigure, arrival_true_reward, per_cell, write_figure
from service.tracking import write_artifacts
from tests.conftest import ROOT, THESIS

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
    """A 3 x 3 grid draws at the smallest panel side (3.2 in): 2 x 3.2 + 1.6 by
    0.85 x 3.2 + 1.5 inches at 100 dpi."""
    mdp, evaluations = thesis
    figure = RewardFigure(mdp)
    assert RewardFigure.applies_to(mdp) and not figure.one_state_per_cell  # coins taken: many states a cell
    pngs = [figure.render(e) for e in evaluations]
    assert [png_size(png) for png in pngs] == [(800, 422)] * len(evaluations)
    assert len(set(pngs)) == len(pngs)  # each participant's R̂ and path, not the first one's again
    assert all(len(png) > 10_000 for png in pngs)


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
    """objectworld: an arrow per cell for the action at t = 0, updated in place."""
    mdp = build_environment({"kind": "objectworld", "size": 6, "seed": 0})
    trajectory = {"start": [0, 0], "cells": [[0, 1], [0, 2], [1, 2]]}
    raw = parse_demonstration_sets([{"participant": "O1", "trajectories": [trajectory]}])
    demo = resolve_batch(mdp=mdp, raw_sets=raw)[0]
    config = EvaluationConfig.from_dict({"irl": {"iterations": 2}, "score": "normalized"})
    (evaluation,) = evaluate(mdp=mdp, demonstrations=[demo], config=config)
    figure = RewardFigure(mdp)
    assert figure.one_state_per_cell
    first, second = figure.render(evaluation), figure.render(evaluation)
    assert png_size(first) == png_size(second)
    assert len(figure._policy_artists) == 0  # arrows are updated in place, not added


def test_a_figure_that_fails_is_reported_not_raised(thesis, tmp_path, monkeypatch):
    """The reason comes back on one line with the password of any URL in it hidden, no
    reward.png is left, and write_artifacts still writes the arrays."""
    mdp, evaluations = thesis
    figure = RewardFigure(mdp)

    def broken(self, evaluation):
        raise OSError("cannot read font cache\nfrom http://lab:hunter2@fonts.example.org/cache")

    monkeypatch.setattr(RewardFigure, "render", broken)
    reason = write_figure(tmp_path, figure=figure, evaluation=evaluations[0])
    assert reason is not None and reason.startswith("OSError: cannot read font cache")
    assert "\n" not in reason and "hunter2" not in reason and "fonts.example.org" in reason
    assert not (tmp_path / FIGURE_NAME).exists()

    folder = tmp_path / "artifacts"
    folder.mkdir()
    assert write_artifacts(folder, evaluation=evaluations[0], figure=figure) == reason
    assert sorted(p.name for p in folder.iterdir()) == ["evaluation.json", "learned_policy.npy", "learned_reward.npy"]


def test_importing_figures_does_not_import_matplotlib():
    code = "import sys, service.figures; assert 'matplotlib' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], cwd=ROOT, check=True, timeout=60)
