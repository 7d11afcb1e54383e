"""``prefeval simulate``: simulated participants whose true verdict is known (prefeval.simulation)."""

from __future__ import annotations

import contextlib
import json
from collections import Counter
from pathlib import Path
from typing import Any

import click

from cli.output import number, print_table, progress_bar
from prefeval.errors import ConfigError
from prefeval.verdict import StudyOptions


def _study_options(config_path: str | None):
    """The score mode and verdict options of an evaluation config or a study file (None: defaults)."""
    # Lazy: yaml and torch (through the evaluation) would slow every `prefeval --help`.
    from prefeval.configuration import read_yaml
    from prefeval.evaluation import EvaluationConfig

    if config_path is None:
        return StudyOptions(), None
    data = read_yaml(config_path, what="configuration") or {}
    if not isinstance(data, dict):
        raise ConfigError(f"{config_path}: a configuration must be a mapping")
    study_environment = data.get("environment")
    try:
        config = EvaluationConfig.from_dict(data, study_file=True)
    except ConfigError as exc:
        raise ConfigError(f"{config_path}: {exc}") from None
    study = config.study
    if isinstance(study_environment, str) and not Path(study_environment).is_absolute():
        study_environment = str(Path(config_path).parent / study_environment)
    return study, study_environment


@click.command()
@click.option(
    "--env", "env", required=True, type=click.Path(exists=True, dir_okay=False), help="Environment YAML/JSON."
)
@click.option(
    "--teachers", "teachers_path", required=True, type=click.Path(exists=True, dir_okay=False),
    help="Teachers YAML: a list of {kind, participants, demonstrations, name, options}.",
)
@click.option(
    "--seed", type=click.IntRange(min=0), default=0, show_default=True, help="The same seed writes the same file."
)
@click.option(
    "--out", "out", required=True, type=click.Path(dir_okay=False), help="JSON Lines file to write ('-': stdout)."
)
@click.option(
    "--config", "config_path", type=click.Path(exists=True, dir_okay=False),
    help="Study file or evaluation YAML: its score mode, beta and verdict options set expected_alpha/expected_verdict.",
)
def simulate(env: str, teachers_path: str, seed: int, out: str, config_path: str | None) -> None:
    """Write simulated participants' demonstration sets, each with its true verdict.

    Each entry of TEACHERS is one kind of simulated participant (thesis 3.1): optimal (π*,
    ties broken at random), thesis (the intermediate reward R̄: coins within 'threshold'
    are one value, 'prefer' breaks its ties), boltzmann ('rationality'), noisy
    ('mistake_rate', 'skip_rate') or quits (stops after 'coins' coins). With 'comparisons: N'
    a teacher also answers N pairwise comparisons by its own reward ('tie_margin': equal below
    it; 'rationality': Bradley–Terry noise); 'demonstrations: 0' for comparisons only. Every set's metadata
    carries teacher, its options, expected_alpha and expected_verdict (exact, of the policy
    optimal under the teacher's own reward: R for optimal, boltzmann and noisy, so α 1) and
    behaviour_alpha (exact, of the teacher's own, possibly noisy, policy). Participant ids are
    s{SEED}-{name}-{NN}: another seed makes other participants, never a later set of the same
    ones. The file is ready for 'prefeval evaluate' or 'prefeval submit'.

    \b
    Example:
      prefeval simulate --env examples/thesis/environment.yaml \\
          --teachers examples/thesis/teachers.yaml --seed 1 --out simulated.jsonl
      prefeval evaluate --env examples/thesis/environment.yaml --demos simulated.jsonl
    """
    # Lazy: yaml and torch (the environments, the simulation) would slow every `prefeval --help`.
    from prefeval.configuration import read_yaml
    from prefeval.environments import load_environment, load_spec, spec_hash
    from prefeval.simulation import parse_teachers
    from prefeval.simulation import simulate as simulate_sets

    options, study_environment = _study_options(config_path)
    spec = load_spec(env)
    if study_environment is not None:
        other = load_spec(study_environment) if isinstance(study_environment, str) else study_environment
        if spec_hash(other) != spec_hash(spec):
            click.echo(
                f"note: the study in {config_path} is on another environment than {env}; simulating on {env}", err=True
            )
    try:
        teachers = parse_teachers(data=read_yaml(teachers_path, what="teachers file"))
    except ConfigError as exc:
        raise ConfigError(f"{teachers_path}: {exc}") from None
    mdp = load_environment(env)
    try:
        # By participant; the bar starts with the first one, so that a bad teachers file's
        # error (checked before any is drawn) is the only thing printed.
        with contextlib.ExitStack() as stack:
            bars: list[Any] = []

            def progress(done: int) -> None:
                if not bars:
                    bars.append(stack.enter_context(progress_bar(sum(t.participants for t in teachers),
                                                                 "simulating participants")))
                bars[0].update(done - bars[0].pos)

            simulation = simulate_sets(spec=spec, teachers=teachers, seed=seed, options=options, mdp=mdp,
                                       progress=progress)
    except ConfigError as exc:
        raise ConfigError(f"{teachers_path}: {exc}") from None

    text = "".join(json.dumps(s.to_json()) + "\n" for s in simulation.sets)
    if out == "-":
        click.echo(text, nl=False)
    else:
        Path(out).write_text(text)
    where = "stdout" if out == "-" else out
    click.echo(
        f"{len(simulation.sets)} demonstration set(s) on {simulation.mdp.name} written to {where}", err=out == "-"
    )
    if out == "-":
        return  # stdout holds the sets only
    rows = []
    start = 0
    for teacher in teachers:
        sets = simulation.sets[start : start + teacher.participants]
        start += teacher.participants
        verdicts = Counter(s.metadata["expected_verdict"] for s in sets)
        rows.append({
            "entry": teacher.entry,
            "teacher": teacher.kind,
            "participants": f"{sets[0].participant} … {sets[-1].participant}" if len(sets) > 1 else sets[0].participant,
            "trajectories": sum(len(s.trajectories) for s in sets),
            "comparisons": sum(len(s.comparisons) for s in sets),
            "expected_alpha": _span([s.metadata["expected_alpha"] for s in sets]),
            "behaviour_alpha": _span([s.metadata["behaviour_alpha"] for s in sets]),
            "expected_verdict": ", ".join(f"{k} {v}" for k, v in sorted(verdicts.items())),
        })
    print_table(rows, list(rows[0]))


def _span(values: list[float]) -> str:
    """One value, or the range of a group's values."""
    low, high = min(values), max(values)
    return number(low) if high - low < 1e-12 else f"{number(low)} – {number(high)}"
