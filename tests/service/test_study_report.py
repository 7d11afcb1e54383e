"""The study report's pieces without a database: figures, the HTML page and the Parquet export."""

from __future__ import annotations

import io
import re

import numpy as np
import pyarrow.parquet as pq
import pytest

from service.read.reports import participant_columns, participants_parquet
from service.render.report_html import render_report
from service.render.study_figures import (
    FIGURE_NAMES,
    VERDICT_STYLE,
    alpha_strip,
    figure_bytes,
    strip_groups,
    study_figures,
    write_study_figures,
)
from tests.samples import ANALYSIS_STUDY

BETA = 115 / 150


def participants() -> list[dict]:
    rows = []
    for i, r in enumerate(ANALYSIS_STUDY):
        rows.append({**r, "participant": f"{r['metadata']['condition']}-{i:02d}", "job": i + 1})
    rows[0]["metadata"] = {"condition": "A", "age": 31, "survey": {"done": True}}
    return rows


def report_document(by=("condition",)) -> dict:
    from service.read.analysis import analyse

    rows = participants()
    return {
        "study": "thesis <conditions>", "description": "A & B, <script>alert(1)</script>",
        "environment": {"name": "thesis-sample", "kind": "coinworld", "n_states": 31, "horizon": 4,
                        "spec_hash": "ab" * 32},
        "reward_observability": "full", "beta": BETA, "beta_fixed": False, "by": list(by), "seed": 0,
        "prefeval_version": "0.1.0", "participants": rows, **analyse(rows=rows, by=by, seed=0),
    }


CURVES = {p["participant"]: {"loss": [3.0, 2.0, 1.0], "visitation_gap": [1.0, 0.1, 0.01]} for p in participants()}


def test_participants_are_grouped_by_the_first_key_else_by_batch():
    rows = participants()
    by_condition = strip_groups(rows, by=["condition", "other"])
    assert by_condition.by == "condition" and by_condition.labels == ["A", "B"]
    assert [len(m) for m in by_condition.members] == [5, 5]
    by_batch = strip_groups(rows)
    assert by_batch.by == "batch" and by_batch.labels == ["b1", "b2"]  # submission order
    one = strip_groups([r for r in rows if r["batch"] == "b1"])
    assert one.by == "study" and [len(m) for m in one.members] == [8]


def test_the_alpha_strip_plot_draws_each_participant_with_its_verdict_marker():
    figures = study_figures(report_document(), curves=CURVES)
    assert list(figures) == list(FIGURE_NAMES)
    ax = figures["alpha_by_group"].axes[0]
    points = {c.get_label(): c.get_offsets() for c in ax.collections if c.get_label() in
              {f"{v} ({n})" for v, n in (("adaptable", 7), ("unadaptable", 3), ("undefined", 0))}}
    assert set(points) == {"adaptable (7)", "unadaptable (3)", "undefined (0)"}
    adaptable = np.asarray(points["adaptable (7)"])
    assert sorted(adaptable[:, 1]) == pytest.approx([0.9] * 5 + [1.0] * 2)
    assert np.all(np.abs(adaptable[:, 0] - np.round(adaptable[:, 0])) < 0.2)  # jittered within its strip
    unadaptable = np.asarray(points["unadaptable (3)"])
    assert np.allclose(unadaptable[:, 1], 8 / 150) and np.all(np.round(unadaptable[:, 0]) == 1)  # condition B
    (beta_line,) = [line for line in ax.get_lines() if line.get_label().startswith("β = ")]
    assert beta_line.get_ydata()[0] == pytest.approx(BETA)
    markers = {label: VERDICT_STYLE[label.split(" ")[0]][1] for label in points}
    assert markers["unadaptable (3)"] == "X"


def test_verdict_counts_and_training_curves():
    figures = study_figures(report_document(), curves=CURVES)
    bars = figures["verdict_counts"].axes[0].containers
    # adaptable, unadaptable, depends, undefined per condition
    assert [[int(b.get_height()) for b in c] for c in bars] == [[5, 2], [0, 3], [0, 0], [0, 0]]
    loss_ax, gap_ax = figures["training_curves"].axes[:2]
    (a, b) = loss_ax.collections
    assert len(a.get_segments()) == 5 and len(b.get_segments()) == 5
    assert np.allclose(a.get_segments()[0], [[1, 3.0], [2, 2.0], [3, 1.0]])
    assert gap_ax.get_yscale() == "log"


def test_figures_are_written_as_png_and_svg(tmp_path):
    figures = study_figures(report_document(), curves={})  # no curve stored: said on the figure
    written = write_study_figures(tmp_path, figures)
    for name in FIGURE_NAMES:
        assert written[name]["png"].read_bytes().startswith(b"\x89PNG")
        assert b"<svg" in written[name]["svg"].read_bytes()[:500]
    assert b"<dc:date>" not in figure_bytes(figures["verdict_counts"], "svg")  # a report again differs by its data only


def test_the_html_report_is_self_contained_and_escapes_what_participants_sent():
    document = report_document()
    document["participants"][1]["participant"] = '<img src="http://evil.example/x.png">'
    figures = {name: figure_bytes(f, "png") for name, f in study_figures(document, curves=CURVES).items()}
    html = render_report(document, definition={"config": {"irl": {"iterations": 50}}, "environment_spec": {
        "kind": "coinworld", "grid": ["#Q#", "NBQ", "#D#"]}}, figures=figures, participant_figures=[("A-00", b"png")])
    assert not re.search(r"""(src|href)\s*=\s*["']?(https?:)?//""", html)  # nothing fetched from anywhere
    assert '&lt;img src=&quot;http://evil.example/x.png&quot;&gt;' in html  # the id as text, never as an image
    assert re.sub(r"&lt;img src=&quot;http://evil\.example", "", html).count("http") == 0
    assert "<script" not in html.lower()  # the description's script is text, not code
    assert "&lt;script&gt;alert(1)&lt;/script&gt;" in html and "thesis &lt;conditions&gt;" in html
    assert html.count('src="data:image/png;base64,') == len(figures) + 1
    assert 'id="groups"' in html and 'id="comparisons"' in html and 'id="participants"' in html
    assert "prefeval 0.1.0" in html and "&quot;iterations&quot;: 50" in html and "NBQ" in html
    assert 'class="verdict-unadaptable"' in html


def test_the_parquet_export_round_trips_with_metadata_columns():
    rows = participants()
    buffer = io.BytesIO()
    participants_parquet(rows, buffer)
    table = pq.read_table(io.BytesIO(buffer.getvalue()))
    assert table.num_rows == len(rows)
    columns = table.column_names
    assert "metadata" not in columns and {"metadata.condition", "metadata.age", "metadata.survey.done"} <= set(columns)
    data = table.to_pylist()
    assert [r["metadata.condition"] for r in data] == [r["metadata"]["condition"] for r in rows]
    assert data[0]["metadata.age"] == 31 and data[1]["metadata.age"] is None
    assert data[0]["metadata.survey.done"] is True
    assert [r["alpha"] for r in data] == [r["alpha"] for r in rows]
    assert [r["participant"] for r in data] == [r["participant"] for r in rows]
    flat = participant_columns(rows)
    assert list(flat[0]) == columns


def test_a_parquet_column_of_mixed_types_becomes_text_and_an_empty_export_keeps_its_columns(tmp_path):
    rows = [{"participant": "P1", "alpha": 1, "metadata": {"code": 7}},
            {"participant": "P2", "alpha": 0.5, "metadata": {"code": "x7"}}]
    path = tmp_path / "p.parquet"
    participants_parquet(rows, path)
    data = pq.read_table(path).to_pylist()
    assert [r["metadata.code"] for r in data] == ["7", '"x7"']  # JSON text: 7 and "x7" stay apart
    assert [r["alpha"] for r in data] == [1.0, 0.5]  # ints among floats are floats
    participants_parquet([], path, columns=["participant", "metadata", "alpha"])
    assert pq.read_table(path).column_names == ["participant", "alpha"]


def test_figures_are_chosen_to_show_each_verdict_and_each_group_first():
    from service.read.reports import chosen_for_figures

    # Ten adaptable participants of condition A first, then one unadaptable of B, one of C.
    candidates = [(job, "adaptable", {"condition": "A"}) for job in range(1, 11)]
    candidates += [(11, "unadaptable", {"condition": "B"}), (12, "adaptable", {"condition": "C"})]
    chosen = chosen_for_figures(candidates, by=["condition"], limit=3)
    assert chosen == [1, 11, 12]  # a figure per verdict and per group, in submission order
    assert chosen_for_figures(candidates, by=[], limit=3) == [1, 2, 11]
    assert chosen_for_figures(candidates, by=["condition"], limit=None) == list(range(1, 13))
    assert chosen_for_figures(candidates[:2], by=["condition"], limit=12) == [1, 2]


def test_the_command_lines_default_figure_count_is_the_services():
    from cli.pipeline import PARTICIPANT_FIGURES as shown
    from service.read.reports import PARTICIPANT_FIGURES

    assert shown == PARTICIPANT_FIGURES


def test_the_report_opens_with_its_counts_and_what_needs_a_look():
    document = report_document()
    rows = document["participants"]
    for i, row in enumerate(rows):
        row["converged"] = i != 3
        row["metadata"] = {**row["metadata"], "expected_verdict": "adaptable"}
    rows[4]["verdict"] = "undefined"
    document["excluded"] = 2
    html = render_report(document, definition={"config": {}, "environment_spec": {}}, figures={})
    counts = dict(re.findall(r"<tr><th>([^<]+)</th><td class=\"number\">([^<]+)</td></tr>",
                             html.split('<table id="counts">')[1].split("</table>")[0]))
    expected = sum(r["verdict"] == "adaptable" for r in rows)
    assert counts == {
        "participants": "10", "converged": "9 of 10", "excluded from the analysis": "2",
        "verdicts as expected (simulated participants)": f"{expected} of 10",
    }
    problems = html.split('<div id="problems">')[1].split("</div>")[0]
    assert f"1 did not converge within the IRL&#x27;s iterations: {rows[3]['participant']}" in problems
    assert f"1 have an undefined verdict: {rows[4]['participant']}" in problems
    assert html.index('id="problems"') < html.index("<h2>Figures</h2>")  # the problems first


def test_equal_alphas_of_200_participants_are_a_swarm_not_a_line():
    """120 participants at α 1 and 80 at 0.9: each point apart from the others (no bar of
    overlapping markers), none drawn past 1 or below β, each within a marker of its α."""
    rows = [{"participant": f"p{i}", "alpha": 1.0 if i < 120 else 0.9, "verdict": "adaptable", "batch": "b"}
            for i in range(200)]
    figure = alpha_strip(strip_groups(rows), beta=BETA)
    ax = figure.axes[0]
    (points,) = [c for c in ax.collections if c.get_label() == "adaptable (200)"]
    drawn = np.asarray(points.get_offsets())
    assert len(drawn) == 200
    pixels = ax.transData.transform(drawn)
    gaps = np.sqrt(((pixels[:, None, :] - pixels[None, :, :]) ** 2).sum(-1)) + np.eye(200) * 1e9
    diameter = np.sqrt(points.get_sizes()[0]) * figure.dpi / 72
    assert gaps.min() > 0.9 * diameter  # no two markers on top of each other
    assert drawn[:, 1].max() <= 1.0 and drawn[:, 1].min() > BETA  # stacked into the band, never across its edges
    assert np.all(np.abs(drawn[:120, 1] - 1.0) < 0.05) and np.all(np.abs(drawn[120:, 1] - 0.9) < 0.05)


def test_every_by_key_has_its_figures_and_run_ids_link_where_a_ui_is_known():
    document = report_document(by=("condition", "batch note"))
    figures = study_figures(document, curves=CURVES)
    assert list(figures) == ["alpha_by_group", "verdict_counts", "alpha_by_group-batch_note",
                             "verdict_counts-batch_note", "training_curves"]
    document["participants"][0]["mlflow_run_id"] = "ab" * 16
    pngs = {name: b"png" for name in figures}

    def link(run: str) -> str:
        return f"https://mlflow.lab.org/#/experiments/7/runs/{run}"

    html = render_report(document, definition={}, figures=pngs, run_link=link,
                         participant_figures=[(document["participants"][0]["participant"], b"png")])
    assert html.count(f'href="https://mlflow.lab.org/#/experiments/7/runs/{"ab" * 16}"') == 2  # table, figure
    assert 'id="figure-alpha_by_group-batch_note"' in html and "By batch note." in html
    plain = render_report(document, definition={}, figures=pngs)
    assert "href=" not in plain and "prefeval ui" in plain
