"""``prefeval``: solve environments and evaluate participants' demonstrations.

Commands stay thin: they parse options, call the science core (and, for study commands, the
service layer) and print. Errors are one clear message and a non-zero exit; ``--debug``
shows the traceback.
"""

from __future__ import annotations

import json
import logging
import math
import os
import sys
import traceback
from typing import Any

import click

from cli.output import horizon_text, interval, number, print_agreement, print_table, progress_bar, terminal_text
from prefeval.errors import ConfigError, ErrorCode, EvaluationError, PrefevalError, SpecError

EXIT_CODES: dict[ErrorCode, int] = {"invalid": 1, "not_found": 1, "forbidden": 1, "conflict": 1, "unavailable": 3}
"""What ``prefeval`` exits with for each kind of user error: 3 where a server is down (worth a retry)."""


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.option("--debug", is_flag=True, help="Show tracebacks instead of one-line errors.")
@click.pass_context
def cli(ctx: click.Context, debug: bool) -> None:
    """prefeval: is each participant's preference compatible with the task?

    Learns every participant's reward with Deep Maximum Entropy IRL, scores the policy it
    implies under the true reward (α) against the least ideal policy (β), and gives a verdict.

    \b
    Example:
      prefeval solve --env examples/thesis/environment.yaml
      prefeval evaluate --env examples/thesis/environment.yaml --demos examples/thesis/participants.jsonl
      prefeval demo          (a whole study, embedded: SQLite, MLflow, no server)
    """
    ctx.ensure_object(dict)
    ctx.obj["debug"] = debug
    _mask_logs()
    # MLflow announces its own store migrations at INFO on stderr; prefeval says what matters.
    os.environ.setdefault("MLFLOW_LOGGING_LEVEL", "WARNING")


def _load(env: str, config_path: str | None):
    """(spec, mdp, config) of an environment file and an optional configuration file."""
    # Lazy, as every import of the science core here: torch would slow every `prefeval --help`.
    from prefeval.environments import build_environment, load_spec
    from prefeval.evaluation import EvaluationConfig

    config = EvaluationConfig.load(config_path) if config_path else EvaluationConfig()
    spec = load_spec(env)
    try:
        mdp = build_environment(spec)
    except SpecError as exc:
        raise SpecError(f"{env}: {exc}") from None
    try:
        config.check_environment(spec)
    except ConfigError as exc:
        raise ConfigError(f"{config_path}: {exc}") from None
    return spec, mdp, config


@cli.command()
@click.option(
    "--env", "env", required=True, type=click.Path(exists=True, dir_okay=False), help="Environment YAML/JSON."
)
@click.option(
    "--config", "config_path", type=click.Path(exists=True, dir_okay=False), help="Evaluation YAML (solver, score)."
)
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
def solve(env: str, config_path: str | None, as_json: bool) -> None:
    """Solve an environment: π*, π̃, their exact returns, β and the ties.

    \b
    Example:
      prefeval solve --env examples/thesis/environment.yaml --json
    """
    from prefeval.evaluation import solve as solve_env  # lazy: torch (see _load)
    from prefeval.evaluation import thresholds
    from prefeval.planning import action_sequence

    _, mdp, config = _load(env, config_path)
    solution = solve_env(mdp=mdp, config=config)
    try:
        beta = thresholds(solution=solution, options=config.study).beta
        beta_note = None
    except EvaluationError as exc:
        beta, beta_note = None, str(exc)
    ties: list[dict[str, Any]] = [
        {"step": int(t), "state": int(s), "actions": [mdp.action_names[a] for a, on in enumerate(acts) if on]}
        for t, s, acts in zip(solution.ties.steps, solution.ties.states, solution.ties.actions)
    ]
    result = {
        "environment": mdp.name,
        "n_states": mdp.n_states,
        "horizon": mdp.horizon,
        "discount": mdp.discount,
        "optimal_return": solution.optimal_return,
        "least_ideal_return": solution.least_ideal_return,
        "worst_return": solution.worst_return,
        "completion_probability": solution.completion_probability,
        "optimal_completion": solution.optimal_completion,
        "required_completion": solution.required_completion,
        "least_ideal_completion": solution.least_ideal_completion,
        "beta": beta,
        "optimality_gap": solution.optimality_gap,
        "has_ties": solution.has_ties,
        "ties": ties,
        "optimal_actions": action_sequence(mdp=mdp, actions=solution.optimal.actions),
        "least_ideal_actions": action_sequence(mdp=mdp, actions=solution.least_ideal.actions),
    }
    if as_json:
        click.echo(json.dumps(result))
        return
    horizon = horizon_text(mdp.horizon, mdp.discount)
    lines = [
        ("environment", f"{mdp.name} ({mdp.n_states:,} states, {horizon})"),
        ("optimal_return", number(solution.optimal_return, 6)),
        ("least_ideal_return", number(solution.least_ideal_return, 6)),
        ("beta", f"{number(beta)} (horizon {horizon})" if beta is not None else f"- ({beta_note})"),
        ("has_ties", f"yes, {len(ties)} tie(s)" if ties else "no"),
    ]
    required = solution.required_completion
    if required is not None and required < 1.0:  # a world that slips: the bar π̂ must reach
        whose = (
            "the study's completion_probability" if config.study.completion_probability is not None
            else "π*'s own; completion_probability sets what the task requires"
        )
        lines.insert(3, ("completion", f"π̂ must reach the goal with probability ≥ {number(required, 6)} ({whose}; "
                                       f"the best policy reaches {number(solution.completion_probability, 6)})"))
    if config.solver != "value_iteration":
        lines.insert(
            2, ("optimality_gap", f"{number(solution.optimality_gap, 6)} ({config.solver} against the exact optimum)")
        )
    for tie in ties[:5]:
        lines.append(("", f"step {tie['step']}, state {tie['state']}: {' = '.join(tie['actions'])}"))
    if len(ties) > 5:
        lines.append(("", f"... and {len(ties) - 5} more (--json lists them all)"))
    if result["optimal_actions"] is not None:
        lines.append(("optimal_actions", " ".join(result["optimal_actions"])))
        lines.append(("least_ideal_actions", " ".join(result["least_ideal_actions"])))
    width = max(len(k) for k, _ in lines)
    for key, value in lines:
        click.echo(f"{key.ljust(width)}  {value}")


@cli.command()
@click.option(
    "--env", "env", required=True, type=click.Path(exists=True, dir_okay=False), help="Environment YAML/JSON."
)
@click.option(
    "--demos", "demos", required=True, multiple=True, type=click.Path(exists=True, dir_okay=False),
    help="Demonstration sets: JSON (one set or a list) or JSON Lines. May be repeated.",
)
@click.option(
    "--config",
    "config_path",
    type=click.Path(exists=True, dir_okay=False),
    help="Evaluation YAML (irl, solver, study options).",
)
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object per set, one per line.")
def evaluate(env: str, demos: tuple[str, ...], config_path: str | None, as_json: bool) -> None:
    """Evaluate demonstration sets in-process (no database): α, β and a verdict for each.

    Every set is checked first; if any trajectory is bad, nothing is learned and every
    problem is listed with its participant, trajectory and step.

    \b
    Example:
      prefeval evaluate --env examples/thesis/environment.yaml \\
          --demos examples/thesis/participants.jsonl --json
    """
    # Lazy: numpy and torch (see _load).
    from prefeval.demonstrations import read_demonstration_files, resolve_batch
    from prefeval.evaluation import evaluate as evaluate_sets

    spec, mdp, config = _load(env, config_path)

    def resolve(raw_sets):
        return resolve_batch(mdp=mdp, raw_sets=raw_sets, pad_with_stay=config.study.pad_with_stay)

    sets = resolve(read_demonstration_files(demos, check=resolve))

    if as_json:
        evaluations = evaluate_sets(mdp=mdp, demonstrations=sets, config=config, spec=spec)
    else:
        # By participant, as they converge: the iteration cap is a bound, not an estimate (a 5 s
        # run showed 1 % and 4 min 35 s left). Deep MaxEnt learns every seed of each in one batch.
        seeds = config.seed_ensemble if config.learner == "demonstrations" else 1
        with progress_bar(len(sets), "IRL, participants converged") as bar:
            done = [0]

            def progress(iteration: int, active: int) -> None:
                converged = min(len(sets), max(done[0], len(sets) - math.ceil(active / seeds)))
                bar.update(converged - done[0])
                done[0] = converged

            evaluations = evaluate_sets(mdp=mdp, demonstrations=sets, config=config, progress=progress, spec=spec)
            bar.update(len(sets) - done[0])

    if as_json:
        for e in evaluations:
            click.echo(json.dumps(e.summary()))
        return
    rows = [
        {
            "participant": e.participant,
            "alpha": number(e.alpha),
            "alpha_interval": interval(e.alpha_min, e.alpha_max),
            "beta": number(e.beta),
            "learned_return": number(e.learned_return, 6),
            "optimal_return": number(e.optimal_return, 6),
            "verdict": e.verdict,
            "preference_case": e.preference_case,
            "learned_actions": " ".join(e.learned_actions) if e.learned_actions is not None else "-",
        }
        for e in evaluations
    ]
    print_table(rows, list(rows[0]) if rows else [])
    if evaluations:
        first = evaluations[0]
        click.echo(f"beta {number(first.beta)} at horizon {horizon_text(first.horizon, mdp.discount)}")
    print_agreement(evaluations)
    for e in evaluations:
        if e.verdict_reason:
            click.echo(terminal_text(f"{e.participant}: {e.verdict} because {e.verdict_reason}"))
        # The ranges come with the robust verdict, or not at all.
        if e.robust_verdict and e.alpha_range is not None and e.beta_range is not None:
            click.echo(terminal_text(
                f"{e.participant}: over the rewards participants could believe, alpha in "
                f"[{number(e.alpha_range[0])}, {number(e.alpha_range[1])}], beta in "
                f"[{number(e.beta_range[0])}, {number(e.beta_range[1])}]: {e.robust_verdict}"
            ))


from cli.pipeline import COMMANDS  # noqa: E402  the study pipeline's commands

for _command in COMMANDS:
    cli.add_command(_command)

from cli.simulate import simulate  # noqa: E402  simulated participants (prefeval.simulation)

cli.add_command(simulate)


def _one_message(text: str) -> str:
    """An error as printed: URL passwords hidden, terminal controls removed (its lines kept)."""
    from service.settings import hide_passwords  # lazy: pydantic-settings would slow `prefeval --help`

    return terminal_text(hide_passwords(text), keep="\n")


def _mask_logs() -> None:
    """Every log record of the process masked (``service.settings.MaskSecrets``), the settings
    module loaded at the first record rather than at the start of every command."""
    previous = logging.getLogRecordFactory()
    if getattr(previous, "masks_secrets", False):
        return

    def masked(*args: Any, **kwargs: Any) -> logging.LogRecord:
        from service.settings import MaskSecrets  # lazy: pydantic-settings at the first record, not every start

        record = previous(*args, **kwargs)
        MaskSecrets().filter(record)
        return record

    masked.masks_secrets = True  # type: ignore[attr-defined]
    logging.setLogRecordFactory(masked)


def _debug_report(exc: BaseException) -> None:
    """The traceback, passwords hidden, and an unavailable server's reason (its ``detail``)."""
    click.echo(_one_message(traceback.format_exc()).rstrip("\n"), err=True)
    detail = getattr(exc, "detail", None)
    if detail:
        click.echo(f"reason: {_one_message(detail)}", err=True)


def main() -> None:
    """Entry point: user errors become one message and exit code 1."""
    debug = "--debug" in sys.argv[1:]
    try:
        cli.main(standalone_mode=False)
    except click.exceptions.Abort:
        click.echo("aborted", err=True)
        sys.exit(130)
    except click.ClickException as exc:
        exc.show()
        sys.exit(exc.exit_code)
    except PrefevalError as exc:
        if debug:
            _debug_report(exc)
            sys.exit(EXIT_CODES[exc.code])
        # A message may quote a participant's name or a server's answer: no terminal controls.
        # An unavailable server's host and database are left to --debug (its ``detail``).
        more = " (run with --debug for the reason)" if getattr(exc, "detail", None) else ""
        click.echo(f"error: {_one_message(str(exc))}{more}", err=True)
        sys.exit(EXIT_CODES[exc.code])
    except Exception as exc:  # anything else is a bug: say so, in one line unless --debug
        if debug:
            _debug_report(exc)
            sys.exit(1)
        message = _one_message(f"{type(exc).__name__}: {exc}")
        click.echo(f"error: {message} (run with --debug for the traceback)", err=True)
        sys.exit(1)


if __name__ == "__main__":
    main()
