"""The study report as one self-contained HTML file: figures embedded as PNG data URIs, the
style inline, no script and no reference to anything outside the file, so that it opens the
same from a laptop, an e-mail attachment or MLflow's artifact view.

Every value that came from a participant or a study file (ids, metadata, descriptions) is
escaped: a report is opened in a browser, and a participant id is hostile input. The one kind
of link out is to the MLflow UI (a run id to its run), where the report is given its address.
"""

from __future__ import annotations

import base64
import json
import math
import re
from collections.abc import Callable, Mapping, Sequence
from datetime import UTC, datetime
from html import escape
from typing import Any

from service.render.study_figures import VERDICT_STYLE, key_suffixes

FIGURE_CAPTIONS = {
    "alpha_by_group": (
        "α of each participant: one point per participant, its marker its verdict, equal α laid side by side "
        "(a beeswarm; where one row is full, the next rows sit a point's height further into the band); the "
        "dashed line is β and the shaded band β ≤ α ≤ 1, where a preference is safe to adopt (adaptable); the "
        "blue bar is the group's mean α."
    ),
    "verdict_counts": "Participants by verdict in each group.",
    "training_curves": (
        "The IRL training curve of each participant's current evaluation, coloured by group: the loss "
        "(negative log-likelihood of the demonstrations) and the gap between the demonstrations' and the "
        "learned policy's state visitation, per iteration."
    ),
}
GROUP_COLUMNS = (
    ("by", "by"), ("value", "group"), ("participants", "participants"), ("adaptable", "adaptable"),
    ("unadaptable", "unadaptable"), ("depends", "depends"), ("undefined", "undefined"),
    ("share_adaptable", "share adaptable"),
    ("share_adaptable_ci", "95% CI (Wilson)"), ("alpha_mean", "α mean"), ("alpha_median", "α median"),
    ("alpha_ci", "α mean 95% CI (bootstrap)"), ("beta", "β"), ("evd_mean", "EVD mean"),
)
COMPARISON_COLUMNS = (
    ("by", "by"), ("a", "a"), ("b", "b"), ("share_difference", "share adaptable a − b"),
    ("share_difference_ci", "95% CI (Newcombe)"), ("fisher_p", "Fisher's exact p"),
    ("fisher_p_holm", "Fisher p, Holm"), ("alpha_difference", "mean α a − b"),
    ("alpha_effect", "α rank-biserial r"), ("alpha_effect_ci", "95% CI (Newcombe 2006)"),
    ("mannwhitney_p", "Mann–Whitney U p"),
    ("mannwhitney_p_holm", "Mann–Whitney p, Holm"), ("small_n", "a group under 5"),
)
PARTICIPANT_COLUMNS = (
    "participant", "batch", "metadata", "alpha", "alpha_min", "alpha_max", "relative_alpha", "beta", "verdict",
    "preference_case", "learned_return",
    "optimal_return", "least_ideal_return", "evd", "iterations", "converged", "mlflow_run_id",
)
MAX_PARTICIPANT_ROWS = 2000
"""Rows of the participant table in the HTML; participants.csv and .parquet have them all."""

STYLE = """
body { font-family: system-ui, -apple-system, "Segoe UI", sans-serif; margin: 2rem auto; max-width: 75rem;
       padding: 0 1rem; color: #1b1b1b; line-height: 1.45; }
h1 { font-size: 1.6rem; margin-bottom: 0.2rem; } h2 { font-size: 1.25rem; margin-top: 2.2rem;
     border-bottom: 1px solid #ddd; padding-bottom: 0.2rem; }
.meta { color: #555; font-size: 0.9rem; }
table { border-collapse: collapse; margin: 0.6rem 0; font-size: 0.86rem; }
div.table { max-width: 100%; overflow-x: auto; }
th, td { border: 1px solid #d4d4d4; padding: 0.25rem 0.5rem; text-align: left; vertical-align: top; }
th { background: #f3f3f3; } td.number { text-align: right; font-variant-numeric: tabular-nums; }
figure { margin: 1rem 0; } figcaption { color: #444; font-size: 0.88rem; max-width: 60rem; }
img { max-width: 100%; height: auto; border: 1px solid #eee; }
pre { background: #f7f7f7; padding: 0.6rem; overflow-x: auto; font-size: 0.8rem; }
.verdict-adaptable { color: #1a7a1a; font-weight: 600; } .verdict-unadaptable { color: #b3261e; font-weight: 600; }
.verdict-undefined { color: #666; font-weight: 600; }
.participants { display: grid; grid-template-columns: repeat(auto-fill, minmax(min(100%, 900px), 1fr)); gap: 1rem; }
"""


def data_uri(png: bytes) -> str:
    return "data:image/png;base64," + base64.b64encode(png).decode("ascii")


def _number(value: Any, digits: int = 4) -> str:
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return "–" if not math.isfinite(value) else f"{value:.{digits}g}"
    return "–" if value is None else str(value)


_LONG_ID = re.compile(r"[0-9a-f]{8}-[0-9a-f]{4}-[0-9a-f]{4}-[0-9a-f]{4}-[0-9a-f]{12}|[0-9a-f]{32}")
"""A batch's UUID or an MLflow run id: shown by their first 8 characters, whole on hover (a
batch id wrapped on 4 lines and pushed the table past the page)."""


RunLink = Callable[[str], str]
"""An MLflow run id → its page in the MLflow UI."""


def _cell(key: str, value: Any, run_link: RunLink | None = None) -> str:
    if isinstance(value, str) and _LONG_ID.fullmatch(value):
        short = f'<code title="{escape(value)}">{escape(value[:8])}…</code>'
        if key == "mlflow_run_id" and run_link is not None:
            short = f'<a href="{escape(run_link(value))}">{short}</a>'
        return f"<td>{short}</td>"
    if key == "verdict" and isinstance(value, str):
        return f'<td class="verdict-{escape(value)}">{escape(value)}</td>'
    if isinstance(value, list) and all(isinstance(v, int | float) for v in value):
        return '<td class="number">[' + ", ".join(_number(v) for v in value) + "]</td>"
    if isinstance(value, dict):
        text = ", ".join(f"{k}={v if isinstance(v, str) else json.dumps(v)}" for k, v in value.items())
        return f"<td>{escape(text)}</td>"
    if isinstance(value, int | float) and not isinstance(value, bool):
        return f'<td class="number">{escape(_number(value))}</td>'
    return f"<td>{escape(_number(value))}</td>"


def _table(
    rows: Sequence[Mapping[str, Any]], columns: Sequence[tuple[str, str]], *, table_id: str,
    run_link: RunLink | None = None,
) -> str:
    head = "".join(f"<th>{escape(title)}</th>" for _, title in columns)
    body = "".join(
        "<tr>" + "".join(_cell(key, row.get(key), run_link) for key, _ in columns) + "</tr>" for row in rows
    )
    # In a box of its own that scrolls sideways: a wide table never widens the page.
    return (
        f'<div class="table"><table id="{table_id}"><thead><tr>{head}</tr></thead>'
        f"<tbody>{body}</tbody></table></div>"
    )


def _definition_list(items: Sequence[tuple[str, Any]]) -> str:
    rows = "".join(f"<tr><th>{escape(k)}</th>{_cell(k, v)}</tr>" for k, v in items)
    return f'<table id="settings"><tbody>{rows}</tbody></table>'


PROBLEMS_SHOWN = 20
"""Participants named in each line of the report's problems; the table and exports have all."""


def _counts_and_problems(participants: Sequence[Mapping[str, Any]], *, excluded: int) -> str:
    """The study's counts, then what needs a look first: participants whose IRL did not converge
    and verdicts that are undefined, by name (at 200 participants they were only in a column)."""
    converged = sum(bool(p.get("converged")) for p in participants)
    counts = [
        ("participants", f"{len(participants):,}"),
        ("converged", f"{converged:,} of {len(participants):,}"),
        ("excluded from the analysis", f"{excluded:,}"),
    ]
    simulated = [p for p in participants if (p.get("metadata") or {}).get("expected_verdict") is not None]
    if simulated:  # the simulation knows each participant's truth (prefeval simulate)
        met = sum(p["verdict"] == p["metadata"]["expected_verdict"] for p in simulated)
        counts.append(("verdicts as expected (simulated participants)", f"{met:,} of {len(simulated):,}"))
    problems = []
    for what, chosen in (
        ("did not converge within the IRL's iterations", [p for p in participants if not p.get("converged")]),
        ("have an undefined verdict", [p for p in participants if p.get("verdict") == "undefined"]),
    ):
        if chosen:
            names = ", ".join(str(p["participant"]) for p in chosen[:PROBLEMS_SHOWN])
            more = f" and {len(chosen) - PROBLEMS_SHOWN:,} more" if len(chosen) > PROBLEMS_SHOWN else ""
            problems.append(f"<li>{len(chosen):,} {escape(what)}: {escape(names)}{more}</li>")
    rows = "".join(f"<tr><th>{escape(k)}</th><td class=\"number\">{escape(v)}</td></tr>" for k, v in counts)
    shown = f'<table id="counts"><tbody>{rows}</tbody></table>'
    if problems:
        shown += '<div id="problems"><h2>Needs a look first</h2><ul>' + "".join(problems) + "</ul></div>"
    return shown


def render_report(
    document: Mapping[str, Any],
    *,
    definition: Mapping[str, Any],
    figures: Mapping[str, bytes],
    participant_figures: Sequence[tuple[str, bytes]] = (),
    generated_at: datetime | None = None,
    run_link: RunLink | None = None,
) -> str:
    """The HTML of a study report. ``document``: ``service.read.reports.study_report``'s;
    ``definition``: the environment spec and configuration; ``figures``: name → PNG bytes;
    ``run_link``: where the MLflow UI shows a run (None: no UI known, ids without links)."""
    generated = (generated_at or datetime.now(UTC)).strftime("%Y-%m-%d %H:%M UTC")
    study = str(document["study"])
    participants = list(document["participants"])
    environment = document["environment"]
    whole = next((g for g in document["groups"] if g["by"] == "study"), None)
    summary = "no evaluations yet"
    if whole is not None and whole["participants"]:
        share = whole["share_adaptable"]
        summary = (
            f"{whole['participants']} participants: {whole['adaptable']} adaptable, {whole['unadaptable']} "
            f"unadaptable, {whole['depends']} depends, {whole['undefined']} undefined"
            + (f"; share adaptable {share:.1%}" if share is not None else "")
        )
    if document.get("excluded"):
        summary += f"; {document['excluded']} excluded from the analysis (prefeval participant exclude)"
    settings = [
        ("environment", f"{environment['name']} ({environment['kind']}, {environment['n_states']:,} states, "
                        f"horizon {environment['horizon']}, spec {environment['spec_hash'][:12]})"),
        ("reward observability", document["reward_observability"]),
        ("β", document["beta"]),
        ("β fixed by the study", document.get("beta_fixed")),
        ("grouped by", ", ".join(document["by"]) or "study and batch"),
        ("bootstrap seed", document["seed"]),
        ("study created", definition.get("created_at")),
    ]
    parts = [
        "<!DOCTYPE html>",
        '<html lang="en"><head><meta charset="utf-8">',
        '<meta name="viewport" content="width=device-width, initial-scale=1">',
        f"<title>prefeval report: {escape(study)}</title>",
        f"<style>{STYLE}</style></head><body>",
        f"<h1>Study {escape(study)}</h1>",
        f'<p id="description">{escape(document.get("description") or "(no description)")}</p>',
        f'<p class="meta">prefeval {escape(str(document["prefeval_version"]))} · generated {generated} · '
        f'<span id="summary">{escape(summary)}</span></p>',
        _counts_and_problems(participants, excluded=int(document.get("excluded") or 0)),
        "<h2>Figures</h2>",
    ]
    key_of = {suffix: key for key, suffix in key_suffixes(document["by"]).items() if suffix}
    for name, png in figures.items():
        base, dash, suffix = name.partition("-")  # a further --by key's figures: NAME-KEY
        caption = FIGURE_CAPTIONS.get(base, name) + (f" By {key_of.get(dash + suffix, suffix)}." if dash else "")
        parts.append(
            f'<figure id="figure-{escape(name)}"><img src="{data_uri(png)}" alt="{escape(caption)}">'
            f"<figcaption>{escape(caption)} Also in {escape(name)}.png and {escape(name)}.svg.</figcaption></figure>"
        )
    parts += [
        "<h2>Groups</h2>",
        "<p>Each participant counts once, with its current evaluation (its latest set's). Share adaptable is "
        "among participants with a verdict; its interval is Wilson's; α's interval is a seeded percentile "
        "bootstrap of the mean.</p>",
        _table(document["groups"], GROUP_COLUMNS, table_id="groups"),
    ]
    if document["comparisons"]:
        parts += [
            "<h2>Comparisons between groups</h2>",
            "<p>For each pair of values of a grouping key: the difference in share adaptable with Newcombe's "
            "interval and Fisher's exact test, and the difference in mean α with the two-sided Mann–Whitney "
            "U test and its effect size, the rank-biserial correlation r (2·P(a's α > b's) − 1, ties counted "
            "half) with Newcombe's 2006 score-type interval. The Holm columns adjust each test's "
            "p-values for the number of pairs of the same key (Holm's step-down method: read those when "
            "several pairs are compared). Where a group has fewer than 5 participants, neither the tests "
            "nor the intervals say much.</p>",
            _table(document["comparisons"], COMPARISON_COLUMNS, table_id="comparisons"),
        ]
    shown = participants[:MAX_PARTICIPANT_ROWS]
    more = len(participants) - len(shown)
    parts += [
        "<h2>Participants</h2>",
        f"<p>{len(participants)} participants"
        + (f"; the first {len(shown)} shown, all of them in participants.csv and participants.parquet" if more else
           "; also in participants.csv and participants.parquet")
        + ".</p>",
        _table(shown, [(c, c.replace("_", " ")) for c in PARTICIPANT_COLUMNS], table_id="participants",
               run_link=run_link),
        '<p class="meta" id="run-links">'
        + ("Each MLflow run id links to its run in the MLflow UI." if run_link is not None else
           "MLflow run ids are not links: no MLflow UI address is known (a local MLflow store). "
           f"<code>prefeval ui {escape(study)}</code> serves the UI on it and opens the study's runs; "
           "with PREFEVAL_MLFLOW_UI_URL set, or a tracking server as MLFLOW_TRACKING_URI, the report "
           "links each run.")
        + "</p>",
    ]
    if participant_figures:
        parts += [
            "<h2>Participant figures</h2>",
            "<p>Left, the task: R as it pays (coin values, the terminal reward on the base), with π* "
            f"(green) and the participant's demonstration (blue). Right, R̂ as learned, with π̂ (red). "
            f"{len(participant_figures)} participants, chosen to show each verdict and each group first "
            "(prefeval report --figures N or all for more); every participant's is reward.png in its "
            "MLflow run.</p>",
            '<div class="participants">',
        ]
        runs = {str(p["participant"]): p.get("mlflow_run_id") for p in participants}
        for participant, png in participant_figures:
            name = escape(participant)
            if run_link is not None and runs.get(participant):
                name = f'<a href="{escape(run_link(runs[participant]))}">{name}</a>'
            parts.append(
                f'<figure><img src="{data_uri(png)}" alt="reward figure of participant {escape(participant)}">'
                f"<figcaption>{name}</figcaption></figure>"
            )
        parts.append("</div>")
    legend = ", ".join(f"{verdict}: {style[1]} {style[0].removeprefix('tab:')}" for verdict, style in
                       VERDICT_STYLE.items())
    parts += [
        "<h2>Settings and environment</h2>",
        _definition_list(settings),
        "<h3>Evaluation configuration</h3>",
        f"<pre>{escape(json.dumps(definition.get('config') or {}, indent=2, sort_keys=True))}</pre>",
        "<h3>Environment specification</h3>",
        f"<pre>{escape(json.dumps(definition.get('environment_spec') or {}, indent=2))}</pre>",
        f'<p class="meta">Markers in the α figure: {escape(legend)}.</p>',
        "</body></html>",
    ]
    return "\n".join(parts) + "\n"
