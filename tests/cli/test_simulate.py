"""``prefeval simulate``: simulated participants, then ``prefeval evaluate`` on them."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from .test_cli import invoke, run_main

ROOT = Path(__file__).resolve().parents[2]
THESIS_ENV = str(ROOT / "examples" / "thesis" / "environment.yaml")
THESIS_STUDY = str(ROOT / "examples" / "thesis" / "study.yaml")
EXAMPLE_TEACHERS = str(ROOT / "examples" / "thesis" / "teachers.yaml")
TEACHERS = """\
- {kind: thesis, name: P-thesis, participants: 2, demonstrations: 1, threshold: 15, prefer: [dime, quarter, nickel]}
- {kind: optimal, participants: 2, demonstrations: 2}
- {kind: quits, participants: 1, demonstrations: 1, coins: 1}
- {kind: boltzmann, participants: 1, demonstrations: 3, rationality: 0.5}
- {kind: noisy, participants: 1, demonstrations: 3, mistake_rate: 0.2, skip_rate: 0.2}
"""


@pytest.fixture
def teachers(tmp_path) -> str:
    path = tmp_path / "teachers.yaml"
    path.write_text(TEACHERS)
    return str(path)


@pytest.fixture
def fast_config(tmp_path) -> str:
    path = tmp_path / "fast.yaml"
    path.write_text("irl: {iterations: 15}\n")
    return str(path)


def simulate(tmp_path, teachers, *extra, seed="3", name="simulated.jsonl") -> Path:
    out = tmp_path / name
    result = invoke("simulate", "--env", THESIS_ENV, "--teachers", teachers, "--seed", seed, "--out", str(out), *extra)
    assert result.exit_code == 0, result.output
    return out


def test_simulate_then_evaluate(tmp_path, teachers, fast_config):
    out = simulate(tmp_path, teachers)
    lines = out.read_text().splitlines()
    assert len(lines) == 7
    sets = [json.loads(line) for line in lines]
    expected = ["thesis", "thesis", "optimal", "optimal", "quits", "boltzmann", "noisy"]
    assert [s["metadata"]["teacher"] for s in sets] == expected
    assert sets[0]["participant"] == "s3-P-thesis-01"  # the seed, then the entry's name

    result = invoke("evaluate", "--env", THESIS_ENV, "--demos", str(out), "--config", fast_config, "--json")
    assert result.exit_code == 0, result.output
    summaries = [json.loads(line) for line in result.stdout.splitlines()]
    assert [s["participant"] for s in summaries] == [s["participant"] for s in sets]
    for summary, submitted in zip(summaries, sets):
        assert summary["metadata"] == submitted["metadata"]
        assert summary["metadata"]["expected_verdict"] in ("adaptable", "unadaptable")
    quits = summaries[4]
    assert quits["metadata"]["expected_verdict"] == "unadaptable"
    assert quits["metadata"]["expected_alpha"] == pytest.approx(23 / 150)


def test_simulate_prints_a_summary(tmp_path, teachers):
    out = tmp_path / "s.jsonl"
    result = invoke("simulate", "--env", THESIS_ENV, "--teachers", teachers, "--out", str(out))
    assert result.exit_code == 0, result.output
    assert f"7 demonstration set(s) on thesis-sample written to {out}" in result.stdout
    rows = [line.split() for line in result.stdout.splitlines()[2:]]
    assert [row[1] for row in rows] == ["thesis", "optimal", "quits", "boltzmann", "noisy"]
    assert "0.9" in rows[0] and "unadaptable" in rows[2]


def test_same_seed_same_bytes(tmp_path, teachers):
    first = simulate(tmp_path, teachers, seed="11", name="a.jsonl").read_bytes()
    again = simulate(tmp_path, teachers, seed="11", name="b.jsonl").read_bytes()
    other = simulate(tmp_path, teachers, seed="12", name="c.jsonl").read_bytes()
    assert first == again
    assert first != other


def test_out_dash_writes_the_sets_to_stdout(monkeypatch, capsys, teachers):
    code, out, err = run_main(
        monkeypatch, capsys, "simulate", "--env", THESIS_ENV, "--teachers", teachers, "--out", "-"
    )
    assert code == 0, err
    assert len([json.loads(line) for line in out.splitlines()]) == 7
    assert "written to stdout" in err
    assert "simulating participants" in err  # the progress bar, on stderr: stdout is the sets only


def test_progress_is_by_participant(teachers):
    from prefeval.configuration import read_yaml
    from prefeval.environments import load_spec
    from prefeval.simulation import parse_teachers
    from prefeval.simulation import simulate as simulate_sets

    seen: list[int] = []
    simulation = simulate_sets(
        spec=load_spec(THESIS_ENV), teachers=parse_teachers(data=read_yaml(teachers, what="teachers")), seed=0,
        progress=seen.append,
    )
    assert seen == list(range(1, len(simulation.sets) + 1))


def test_config_sets_the_score_and_beta(tmp_path, teachers):
    fixed = tmp_path / "strict.yaml"
    fixed.write_text("beta: 0.95\n")
    sets = [json.loads(line) for line in simulate(tmp_path, teachers, "--config", str(fixed)).read_text().splitlines()]
    assert sets[0]["metadata"]["expected_alpha"] == pytest.approx(0.9)
    assert sets[0]["metadata"]["expected_verdict"] == "unadaptable"  # 0.9 < the fixed β 0.95

    normalized = tmp_path / "normalized.yaml"
    normalized.write_text("score: normalized\n")
    sets = [
        json.loads(line)
        for line in simulate(tmp_path, teachers, "--config", str(normalized), name="n.jsonl").read_text().splitlines()
    ]
    solved = json.loads(invoke("solve", "--env", THESIS_ENV, "--json").stdout)
    worst = solved["worst_return"]
    assert sets[0]["metadata"]["expected_alpha"] == pytest.approx((135 - worst) / (150 - worst))


def test_a_study_file_is_a_config(tmp_path, teachers):
    sets = [
        json.loads(line) for line in simulate(tmp_path, teachers, "--config", THESIS_STUDY).read_text().splitlines()
    ]
    assert sets[0]["metadata"]["expected_alpha"] == pytest.approx(0.9)
    assert sets[0]["metadata"]["expected_verdict"] == "adaptable"


def test_the_example_teachers_file(tmp_path):
    sets = [json.loads(line) for line in simulate(tmp_path, EXAMPLE_TEACHERS).read_text().splitlines()]
    assert len(sets) == 30
    assert {s["metadata"]["teacher"] for s in sets} == {"optimal", "thesis", "quits", "boltzmann", "noisy"}


@pytest.mark.parametrize(
    "content, message",
    [
        (
            "- {kind: noisy, participants: 1, demonstrations: 1, mistake_rate: 2}\n",
            "teachers entry 1 (noisy): 'mistake_rate' must be a number in [0, 1]",
        ),
        (
            "- {kind: optimal, participants: 1, demonstrations: 1}\n"
            "- {kind: optimal, participants: 1, demonstrations: 1, colour: red}\n",
            "teachers entry 2 (optimal): unknown key 'colour'",
        ),
        (
            "- {kind: thesis, participants: 1, demonstrations: 1, prefer: [penny]}\n",
            "teachers entry 1 (thesis): 'prefer' names unknown coin(s) 'penny'",
        ),
        ("kind: optimal\n", "non-empty list of entries"),
        ("- {kind: quits, participants: 1, demonstrations: 1, coins: 1, comparisons: 3}\n",
         "teachers entry 1 (quits): a quits teacher has no reward to compare by"),
        ("- {kind: optimal, participants: 1, demonstrations: 0}\n",
         "teachers entry 1 (optimal): 'demonstrations' and 'comparisons' are both 0"),
        ("- {kind: optimal, participants: 1, demonstrations: 1, comparisons: 2, tie_margin: -1}\n",
         "teachers entry 1 (optimal): 'tie_margin' must be a number >= 0, got -1"),
        ("- {kind: optimal, participants: 1, demonstrations: 1, rationality: 2}\n",
         "teachers entry 1 (optimal): unknown key 'rationality'"),
        ("- [unclosed\n", "not valid YAML"),
    ],
)
def test_bad_teachers_file_is_one_clear_error(monkeypatch, capsys, tmp_path, content, message):
    path = tmp_path / "teachers.yaml"
    path.write_text(content)
    code, _out, err = run_main(
        monkeypatch,
        capsys,
        "simulate",
        "--env",
        THESIS_ENV,
        "--teachers",
        str(path),
        "--out",
        str(tmp_path / "x.jsonl"),
    )
    assert code == 1
    assert err.startswith(f"error: {path}") and message in err, err
    assert "Traceback" not in err
    assert not (tmp_path / "x.jsonl").exists()


def test_coin_world_teacher_on_another_world(monkeypatch, capsys, tmp_path):
    env = tmp_path / "grid.yaml"
    env.write_text("kind: gridworld\nsize: 3\n")
    path = tmp_path / "teachers.yaml"
    path.write_text(
        "- {kind: optimal, participants: 1, demonstrations: 1}\n"
        "- {kind: quits, participants: 1, demonstrations: 1, coins: 1}\n"
    )
    code, _, err = run_main(
        monkeypatch, capsys, "simulate", "--env", str(env), "--teachers", str(path), "--out", str(tmp_path / "x.jsonl")
    )
    assert code == 1
    assert "teachers entry 2 (quits): this teacher needs a coin world" in err


COMPARERS = """\
- {kind: optimal, participants: 2, demonstrations: 0, comparisons: 12}
- {kind: thesis, participants: 1, demonstrations: 1, comparisons: 40, threshold: 15, prefer: [dime, quarter, nickel]}
- {kind: boltzmann, participants: 1, demonstrations: 1, comparisons: 30, rationality: 0.05, tie_margin: 0.5}
"""


def test_comparers(tmp_path):
    teachers = tmp_path / "comparers.yaml"
    teachers.write_text(COMPARERS)
    out = simulate(tmp_path, str(teachers))
    assert simulate(tmp_path, str(teachers), name="again.jsonl").read_bytes() == out.read_bytes()
    assert simulate(tmp_path, str(teachers), seed="4", name="other.jsonl").read_bytes() != out.read_bytes()
    sets = [json.loads(line) for line in out.read_text().splitlines()]
    assert [len(s.get("comparisons", [])) for s in sets] == [12, 12, 40, 30]
    assert "trajectories" not in sets[0] and len(sets[2]["trajectories"]) == 1
    assert [s["metadata"]["expected_alpha"] for s in sets[:3]] == pytest.approx([1.0, 1.0, 0.9])
    assert sets[3]["metadata"]["tie_margin"] == 0.5 and sets[3]["metadata"]["rationality"] == 0.05
    for s in sets:
        for c in s["comparisons"]:
            assert set(c) == {"a", "b", "preferred"} and c["a"] != c["b"] and c["preferred"] in ("a", "b", "equal")
    from prefeval.demonstrations import parse_demonstration_sets, resolve_batch, true_return
    from prefeval.environments import load_environment

    mdp = load_environment(THESIS_ENV)
    resolved = resolve_batch(mdp=mdp, raw_sets=parse_demonstration_sets(sets))
    for c in resolved[0].comparisons:  # the optimal teacher answers by R, without noise
        difference = true_return(mdp, c.a) - true_return(mdp, c.b)
        assert c.preferred == ("equal" if abs(difference) < 1e-6 else "a" if difference > 0 else "b")
    # The thesis teacher answers by R̄ (every coin 13.33), then its preference (dime first): it
    # puts a dime and a quarter (135) above two quarters (150), against R.
    assert any(
        c.preferred != "equal" and (true_return(mdp, c.a) > true_return(mdp, c.b)) != (c.preferred == "a")
        for c in resolved[2].comparisons
    )
    # Bradley–Terry noise at rationality 0.05 answers some pairs against R.
    noisy = [c for c in resolved[3].comparisons if c.preferred != "equal"]
    assert any((true_return(mdp, c.a) > true_return(mdp, c.b)) != (c.preferred == "a") for c in noisy)

    result = invoke("evaluate", "--env", THESIS_ENV, "--demos", str(out), "--json", "--config", str(
        _config(tmp_path, "learner: comparisons\ncomparisons: {iterations: 30, ensemble: 2}\n")
    ))
    assert result.exit_code == 0, result.output
    summaries = [json.loads(line) for line in result.stdout.splitlines()]
    assert [s["learner"] for s in summaries] == ["comparisons"] * 4
    assert all(0.0 <= s["comparison_accuracy"] <= 1.0 for s in summaries)


def _config(tmp_path, text):
    path = tmp_path / "comparisons.yaml"
    path.write_text(text)
    return path
