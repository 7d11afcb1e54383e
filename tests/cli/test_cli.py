"""The ``prefeval`` command line on the thesis sample (examples/thesis)."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from cli.main import cli, main
from prefeval.demonstrations import parse_demonstration_sets, resolve_demonstrations
from prefeval.environments import load_environment
from prefeval.evaluation import solve as solve_env

ROOT = Path(__file__).resolve().parents[2]
THESIS_ENV = str(ROOT / "examples" / "thesis" / "environment.yaml")
THESIS_DEMOS = str(ROOT / "examples" / "thesis" / "participants.jsonl")
OPTIMAL_SEQUENCES = (["Up", "Down", "Right", "Left"], ["Right", "Left", "Up", "Down"])
SUMMARY_KEYS = {
    "participant", "optimal_return", "least_ideal_return", "beta", "learned_return", "alpha",
    "verdict", "preference_case", "has_ties", "learned_actions",
}


def invoke(*args: str):
    result = CliRunner().invoke(cli, list(args))
    return result


def run_main(monkeypatch, capsys, *args: str) -> tuple[int, str, str]:
    """Run the ``prefeval`` entry point in-process: (exit code, stdout, stderr)."""
    monkeypatch.setattr(sys, "argv", ["prefeval", *args])
    code = 0
    try:
        main()
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else 1
    out, err = capsys.readouterr()
    return code, out, err


def write_demos(path: Path, *sets: dict) -> str:
    path.write_text("".join(json.dumps(s) + "\n" for s in sets))
    return str(path)


@pytest.fixture
def bad_action_demos(tmp_path) -> str:
    return write_demos(
        tmp_path / "bad.jsonl",
        {"participant": "P01", "trajectories": [{"actions": ["Down", "Up", "Right", "Left"]}]},
        {"participant": "P07", "trajectories": [
            {"actions": ["Up", "Down", "Right", "Left"]},
            {"actions": ["Down", "Up", "Jump", "Left"]},
        ]},
    )


def _true_return(actions: list[str]) -> float:
    mdp = load_environment(THESIS_ENV)
    [raw] = parse_demonstration_sets({"participant": "check", "trajectories": [{"actions": actions}]})
    return float(resolve_demonstrations(mdp=mdp, raw=raw).true_returns(mdp)[0])


# -- solve --------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def solved() -> dict:
    result = invoke("solve", "--env", THESIS_ENV, "--json")
    assert result.exit_code == 0, result.output
    return json.loads(result.stdout)


def test_solve_json(solved):
    assert solved["n_states"] > 0
    assert solved["horizon"] == 4
    assert solved["optimal_return"] == pytest.approx(150)
    assert solved["least_ideal_return"] == pytest.approx(115)
    assert solved["beta"] == pytest.approx(115 / 150)
    assert solved["has_ties"] is True
    assert solved["ties"]  # the first step: Up and Right are equally good


def test_solve_optimal_actions_earn_the_optimal_return(solved):
    actions = solved["optimal_actions"]
    assert isinstance(actions, list) and len(actions) == 4
    assert actions in OPTIMAL_SEQUENCES
    assert _true_return(actions) == pytest.approx(150)


def test_solve_human_readable():
    result = invoke("solve", "--env", THESIS_ENV)
    assert result.exit_code == 0, result.output
    fields = dict(
        re.split(r"\s{2,}", line.strip(), maxsplit=1)
        for line in result.stdout.splitlines()
        if line and not line.startswith(" ")
    )
    assert fields["optimal_return"] == "150"
    assert fields["least_ideal_return"] == "115"
    beta, horizon = fields["beta"].split(" ", 1)
    assert float(beta) == pytest.approx(115 / 150, abs=1e-4)
    assert horizon == "(horizon 4 steps)"  # β depends on the horizon, so it is printed with it
    assert fields["has_ties"].startswith("yes")
    assert fields["optimal_actions"].split() in OPTIMAL_SEQUENCES
    assert "thesis-sample" in fields["environment"]

    assert "completion" not in fields  # deterministic: π̂ completes with 1 or 0, no bar to print


SLIP_CORRIDOR = """kind: coinworld
name: slip-corridor
grid: ["Q..B..D"]
coins: {Q: {name: quarter, value: 25}, D: {name: dime, value: 10}}
n_coins: 1
horizon: 6
slip: 0.1
"""


def test_solve_prints_the_completion_a_world_that_slips_requires(tmp_path):
    """The bar π̂ must reach is π*'s own probability of completing, by an exact recursion over the
    horizon written here; a study's completion_probability replaces it."""
    env = tmp_path / "slip.yaml"
    env.write_text(SLIP_CORRIDOR)
    solved = json.loads(invoke("solve", "--env", str(env), "--json").stdout)
    mdp = load_environment(str(env))
    policy = solve_env(mdp=mdp).optimal.actions.numpy()[..., 0]  # [T, S]
    states = np.arange(mdp.n_states)
    reach = np.zeros(mdp.n_states)  # P(a goal within the steps left), from the last step back
    for t in reversed(range(mdp.horizon)):
        arrive = mdp.goal[mdp.successors] + ~mdp.terminal[mdp.successors] * reach[mdp.successors]  # [S, U]
        reach = np.where(mdp.terminal, 0.0, (mdp.probabilities[states, policy[t]] * arrive).sum(-1))
    expected = float(mdp.start @ reach)
    assert 0.5 < expected < 1.0  # the slip costs some completions within the horizon
    assert solved["optimal_completion"] == pytest.approx(expected, abs=1e-12)
    assert solved["required_completion"] == pytest.approx(expected, abs=1e-12)
    text = invoke("solve", "--env", str(env)).stdout
    (line,) = [line for line in text.splitlines() if line.startswith("completion")]
    assert f"≥ {expected:.6g} (π*'s own" in line, line
    config = tmp_path / "config.yaml"
    config.write_text("completion_probability: 0.5\n")
    text = invoke("solve", "--env", str(env), "--config", str(config)).stdout
    (line,) = [line for line in text.splitlines() if line.startswith("completion")]
    assert "≥ 0.5 (the study's completion_probability" in line, line


# -- evaluate -----------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def evaluated_output() -> str:
    result = invoke("evaluate", "--env", THESIS_ENV, "--demos", THESIS_DEMOS, "--json")
    assert result.exit_code == 0, result.output
    return result.stdout


def test_evaluate_json_of_the_thesis_sample_is_byte_for_byte_what_it_was(evaluated_output):
    """expected/thesis-evaluate.jsonl is ``evaluate --json`` of the thesis sample at 5a07e72,
    before service/ was split into rooms (issue 18): moving code changed no result. A change
    that means to change a result regenerates the file and says why in its commit."""
    expected = (Path(__file__).parent / "expected" / "thesis-evaluate.jsonl").read_text()
    assert evaluated_output == expected


@pytest.fixture(scope="module")
def evaluated(evaluated_output) -> dict[str, dict]:
    lines = evaluated_output.splitlines()
    assert len(lines) == 3
    summaries = [json.loads(line) for line in lines]  # one JSON object per line
    return {s["participant"]: s for s in summaries}


def test_evaluate_json_has_every_key(evaluated):
    assert list(evaluated) == ["P01-adaptable", "P02-unadaptable", "P03-optimal"]
    for summary in evaluated.values():
        assert set(summary) >= SUMMARY_KEYS, SUMMARY_KEYS - set(summary)
        assert summary["optimal_return"] == pytest.approx(150)
        assert summary["least_ideal_return"] == pytest.approx(115)
        assert summary["beta"] == pytest.approx(115 / 150)
        assert summary["has_ties"] is True
        assert summary["alpha"] == pytest.approx(summary["learned_return"] / 150)


def test_evaluate_thesis_adaptable(evaluated):
    p = evaluated["P01-adaptable"]
    assert p["alpha"] == pytest.approx(0.9)
    assert p["learned_return"] == pytest.approx(135)
    assert p["verdict"] == "adaptable"
    assert p["learned_actions"] == ["Down", "Up", "Right", "Left"]


def test_evaluate_thesis_unadaptable(evaluated):
    p = evaluated["P02-unadaptable"]
    assert p["alpha"] == pytest.approx(8 / 150)
    assert p["verdict"] == "unadaptable"


def test_evaluate_thesis_optimal(evaluated):
    p = evaluated["P03-optimal"]
    assert p["alpha"] == pytest.approx(1.0)
    assert p["verdict"] == "adaptable"
    assert p["preference_case"] == "tie_breaking"


def test_evaluate_table():
    result = invoke("evaluate", "--env", THESIS_ENV, "--demos", THESIS_DEMOS)
    assert result.exit_code == 0, result.output
    header, *rows, beta_line, reason = result.stdout.splitlines()
    assert beta_line == "beta 0.7667 at horizon 4 steps"
    # A π̂ that never completes the task is unadaptable, and the table says why.
    assert reason == (
        "P02-unadaptable: unadaptable because π̂ completes the task with probability 0 < the required 1 "
        "(thesis 6.3: β exists to make π̂ complete the task); the participant's one demonstration does not reach a goal"
    )
    columns = re.split(r"\s{2,}", header.strip())
    assert columns[0] == "participant" and "verdict" in columns and "alpha" in columns
    table = {cells[0]: dict(zip(columns, cells)) for cells in (re.split(r"\s{2,}", r.strip()) for r in rows)}
    assert {name: row["verdict"] for name, row in table.items()} == {
        "P01-adaptable": "adaptable",
        "P02-unadaptable": "unadaptable",
        "P03-optimal": "adaptable",
    }
    assert float(table["P01-adaptable"]["alpha"]) == pytest.approx(0.9)
    assert table["P01-adaptable"]["alpha_interval"] == "0.9"  # no seed and no tie of R̂ moves it
    assert table["P03-optimal"]["preference_case"] == "tie_breaking"


def test_evaluate_unknown_reward_observability_is_undefined(tmp_path):
    config = tmp_path / "study.yaml"
    config.write_text("reward_observability: unknown\n")
    result = invoke("evaluate", "--env", THESIS_ENV, "--demos", THESIS_DEMOS, "--config", str(config), "--json")
    assert result.exit_code == 0, result.output
    summaries = [json.loads(line) for line in result.stdout.splitlines()]
    assert len(summaries) == 3
    for s in summaries:
        assert s["verdict"] == "undefined", s["participant"]
        assert s["preference_case"] == "undefined", s["participant"]


# -- user errors --------------------------------------------------------------------------------

def test_config_with_unknown_key_fails(tmp_path, monkeypatch, capsys):
    config = tmp_path / "typo.yaml"
    config.write_text("reward_observabilty: full\n")
    assert invoke("evaluate", "--env", THESIS_ENV, "--demos", THESIS_DEMOS, "--config", str(config)).exit_code == 1
    code, out, err = run_main(
        monkeypatch, capsys, "evaluate", "--env", THESIS_ENV, "--demos", THESIS_DEMOS, "--config", str(config)
    )
    assert code == 1
    assert out == ""
    assert err.startswith("error: ")
    assert "unknown key 'reward_observabilty' (did you mean 'reward_observability'?)" in err


def test_demos_with_unknown_action_fail(bad_action_demos, monkeypatch, capsys):
    result = invoke("evaluate", "--env", THESIS_ENV, "--demos", bad_action_demos, "--json")
    assert result.exit_code == 1
    assert result.stdout == ""
    code, out, err = run_main(monkeypatch, capsys, "evaluate", "--env", THESIS_ENV, "--demos", bad_action_demos)
    assert code == 1
    assert out == ""  # nothing is learned or printed
    assert err.count("\n") == 1 and err.startswith("error: ")
    assert "participant P07" in err and "trajectory 2" in err and "step 3" in err
    assert "unknown action 'Jump'" in err
    assert "Traceback" not in err


def test_usage_error_exit_code(monkeypatch, capsys):
    code, _out, err = run_main(monkeypatch, capsys, "solve")
    assert code == 2
    assert "--env" in err


@pytest.mark.parametrize("command", [(), ("solve",), ("evaluate",)])
def test_help_shows_an_example(command):
    result = invoke(*command, "--help")
    assert result.exit_code == 0
    assert "Example" in result.stdout
    assert "examples/thesis/environment.yaml" in result.stdout


# -- the installed entry point ------------------------------------------------------------------

def _entry_point() -> list[str]:
    script = Path(sys.executable).parent / "prefeval"
    return [str(script)] if script.exists() else [sys.executable, "-m", "cli.main"]


def test_entry_point_user_error_is_one_line_and_debug_shows_traceback(bad_action_demos):
    args = ["evaluate", "--env", THESIS_ENV, "--demos", bad_action_demos]
    plain = subprocess.run([*_entry_point(), *args], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert plain.returncode == 1
    assert plain.stdout == ""
    assert plain.stderr.startswith("error: ")
    assert len(plain.stderr.splitlines()) == 1, plain.stderr
    assert "Traceback" not in plain.stderr
    assert "participant P07, trajectory 2, step 3" in plain.stderr

    debug = subprocess.run([*_entry_point(), "--debug", *args], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert debug.returncode != 0
    assert debug.stdout == ""
    assert "Traceback (most recent call last)" in debug.stderr
    assert "DemonstrationError" in debug.stderr


def test_the_tabular_example_from_the_readme():
    solved = json.loads(invoke("solve", "--env", str(ROOT / "examples" / "tabular" / "chain.json"), "--json").output)
    assert solved["optimal_return"] == pytest.approx(10.0)
    assert solved["least_ideal_return"] == pytest.approx(9.0)  # one wasted step to the left
    assert solved["optimal_actions"] == ["right", "right"]
    lines = invoke(
        "evaluate",
        "--env",
        str(ROOT / "examples" / "tabular" / "chain.json"),
        "--demos",
        str(ROOT / "examples" / "tabular" / "participants.json"),
        "--json",
    ).output.splitlines()
    by_participant = {r["participant"]: r for r in map(json.loads, lines)}
    assert by_participant["C01"]["alpha"] == pytest.approx(1.0)
    assert by_participant["C02"]["alpha"] == pytest.approx(0.9)
    assert by_participant["C02"]["verdict"] == "adaptable"  # α = β


def test_help_imports_neither_torch_nor_mlflow():
    """`prefeval --help` and every command's --help start fast: the heavy libraries load when a
    command that needs them runs."""
    import subprocess

    code = (
        "import sys\n"
        "from click.testing import CliRunner\n"
        "from cli.main import cli\n"
        "for args in (['--help'], ['solve', '--help'], ['submit', '--help'], ['results', '--help']):\n"
        "    assert CliRunner().invoke(cli, args).exit_code == 0, args\n"
        "print(sorted(m for m in ('torch', 'mlflow', 'matplotlib', 'sqlalchemy') if m in sys.modules))\n"
    )
    result = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "[]"
