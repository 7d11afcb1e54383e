"""The MLflow UI over the demo study, as a researcher opens it: headless Chromium, each page
with a fresh profile (nothing in the browser's storage), after the study folder was moved.

``prefeval demo`` runs in one folder, one participant sends a new set (so one run is
superseded), the folder is moved, and ``prefeval ui`` is started in the new place the way
docs/deployment.md says (relative store and artifact paths). Expected values are read from the
demo's own SQL results, never typed in.
"""

from __future__ import annotations

import html
import json
import os
import re
import shutil
import sqlite3
import subprocess
import sys
import time
import urllib.request
from html.parser import HTMLParser
from pathlib import Path

import pytest

from service.tracking import VERDICT_COLOURS, VIEW_LINK_TEXT, VIEW_TAG
from tests.browser.devtools import DevTools
from tests.harness import Process, command_environment

ROOT = Path(__file__).resolve().parents[2]
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
SERVER_START_SECONDS = 240  # MLflow's server imports a lot; a loaded CI machine is slow
UI_BUDGET_MS = 30_000  # virtual time for a screenshot's JS app to fetch the runs and render
UI_WAIT_SECONDS = 120  # real time for a page to show what a test waits for, on a loaded CI machine
SCREENSHOT_VARIABLE = "PREFEVAL_TEST_SCREENSHOTS"
"""A folder: the runs table is also saved there as mlflow-runs.png (a second browser run)."""


@pytest.fixture(scope="module")
def moved_demo(tmp_path_factory) -> Path:
    """The demo study made in one folder, then moved to another."""
    made = tmp_path_factory.mktemp("demo-made")
    env = command_environment({})
    done = subprocess.run(
        [str(Path(sys.executable).with_name("prefeval")), "demo"], cwd=made, env=env,
        capture_output=True, text=True, timeout=600,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    assert "'prefeval ui thesis-sample' opens the study's runs" in done.stdout
    # P02 sends P03's demonstration: a new current evaluation, its first one superseded.
    sets = [json.loads(line) for line in (ROOT / "examples" / "thesis" / "participants.jsonl").read_text().splitlines()]
    (made / "again.json").write_text(json.dumps({**sets[1], "trajectories": sets[2]["trajectories"]}))
    again = subprocess.run(
        [str(Path(sys.executable).with_name("prefeval")), "submit", "thesis-sample", "again.json"], cwd=made, env=env,
        capture_output=True, text=True, timeout=600,
    )
    assert again.returncode == 0, again.stderr[-3000:]
    assert "'prefeval ui thesis-sample' opens the study's runs" in again.stdout
    moved = tmp_path_factory.mktemp("demo-moved") / "study"
    shutil.move(str(made), moved)
    return moved


@pytest.fixture(scope="module")
def mlflow_ui(moved_demo):
    """``prefeval ui thesis-sample`` in the moved folder, as the demo says: the runs table's
    address it prints (its MLflow UI on a free loopback port, one worker)."""
    server = Process(log=moved_demo / "mlflow-ui.log", cwd=moved_demo, env=command_environment({}))
    server.spawn([str(Path(sys.executable).with_name("prefeval")), "ui", "thesis-sample", "--no-browser"])
    deadline = time.monotonic() + SERVER_START_SECONDS
    try:
        while not (printed := [line for line in server.text().splitlines() if line.startswith("http://127.0.0.1:")]):
            if server.poll() is not None or time.monotonic() > deadline:
                raise AssertionError(f"prefeval ui printed no address:\n{server.tail()}")
            time.sleep(0.2)
        page = printed[0]
        assert "workflowType=machine_learning" in page and "/runs?" in page, page
        yield page.split("/#/", 1)[0]
    finally:
        server.stop(timeout=15)


def rendered(chromium, url: str, ready: str, *, what: str, window: tuple[int, int] = (1600, 1000)) -> str:
    """The DOM of ``url`` in a fresh profile once the JavaScript expression ``ready`` holds.
    Polled in real time: a virtual-time budget ends early when MLflow's fetches are slow."""
    tools = DevTools(chromium.binary, timeout=UI_WAIT_SECONDS)
    try:
        tools.viewport(*window)
        tools.navigate(url)
        tools.wait(ready, what=what)
        return tools.evaluate("document.documentElement.outerHTML")
    finally:
        tools.close()


def has_text(text: str) -> str:
    """A ``ready`` expression: the page's DOM holds ``text``."""
    return f"document.documentElement.innerHTML.includes({json.dumps(text)})"


def grid_rows(count: int) -> str:
    """A ``ready`` expression: the runs table shows ``count`` run names."""
    return f"document.querySelectorAll('[role=gridcell][col-id=\"attributes.`Run Name`\"]').length >= {count}"


def demo_results(folder: Path, *, current: bool = True) -> dict[str, dict]:
    """{participant: alpha, beta, verdict, run id} of each participant's current evaluation (its
    latest job's) from the demo's SQL store; with ``current`` False, of the superseded ones."""
    with sqlite3.connect(folder / "prefeval.db") as c:
        rows = c.execute(
            "SELECT p.external_id, e.alpha, e.beta, e.verdict, e.mlflow_run_id, s.mlflow_experiment_id,"
            " e.job_id = (SELECT MAX(o.job_id) FROM evaluations o WHERE o.participant_id = e.participant_id)"
            " FROM evaluations e JOIN participants p ON p.id = e.participant_id JOIN studies s ON s.id = e.study_id"
        ).fetchall()
    assert rows, "the demo stored no evaluations"
    return {
        r[0]: {"alpha": r[1], "beta": r[2], "verdict": r[3], "run_id": r[4], "experiment_id": r[5]}
        for r in rows if bool(r[6]) == current
    }


def shown_rows(dom: str, participants) -> dict[str, dict[str, str]]:
    """The runs table's rows of ``dom`` by participant (the run's name, after its colour chip);
    a row of no participant under its own name."""
    parser = GridCells()
    parser.feed(dom)
    rows: dict[str, dict[str, str]] = {}
    for cells in parser.rows.values():
        name = cells.get("attributes.`Run Name`", "")
        if not name:
            continue
        rows[next((p for p in participants if name.endswith(p)), name)] = cells
    return rows


def links(dom: str) -> list[tuple[str, str]]:
    """(href, text) of every link in ``dom``."""
    return [(html.unescape(href), html.unescape(re.sub(r"<[^>]+>", "", text)).strip())
            for href, text in re.findall(r'<a\b[^>]*?href="([^"]*)"[^>]*>(.*?)</a>', dom, flags=re.S)]


class GridCells(HTMLParser):
    """The text of each cell of the runs table (ag-grid: ``role=gridcell`` with a ``col-id``),
    by the ``row-index`` of its row: the pinned and the scrolled parts of a row share it."""

    VOID = frozenset({"area", "base", "br", "col", "embed", "hr", "img", "input", "link", "meta", "source", "wbr"})

    def __init__(self) -> None:
        super().__init__()
        self.rows: dict[str, dict[str, str]] = {}
        self._stack: list[tuple[str, str | None, list[str]]] = []
        self._row: str | None = None

    def handle_starttag(self, tag, attrs):
        if tag in self.VOID:
            return
        a = dict(attrs)
        if "row-index" in a:
            self._row = a["row-index"]
        self._stack.append((tag, a.get("col-id") if a.get("role") == "gridcell" else None, []))

    def handle_endtag(self, tag):
        while self._stack:
            name, column, text = self._stack.pop()
            if column is not None and self._row is not None:
                self.rows.setdefault(self._row, {})[column] = "".join(text).strip()
            elif self._stack:
                self._stack[-1][2].extend(text)
            if name == tag:
                return

    def handle_data(self, data):
        if self._stack:
            self._stack[-1][2].append(data)


def test_a_moved_study_folder_still_serves_its_figures(moved_demo, mlflow_ui):
    for participant, result in demo_results(moved_demo).items():
        url = f"{mlflow_ui}/get-artifact?path=reward.png&run_uuid={result['run_id']}"
        with urllib.request.urlopen(url, timeout=30) as answer:
            assert answer.read(8) == PNG_SIGNATURE, participant
        url = f"{mlflow_ui}/get-artifact?path=demonstrations.json&run_uuid={result['run_id']}"
        with urllib.request.urlopen(url, timeout=30) as answer:
            assert json.loads(answer.read())["participant"] == participant


@pytest.mark.slow
def test_the_runs_table_shows_alpha_beta_and_the_verdict(moved_demo, mlflow_ui, chromium):
    results = demo_results(moved_demo)
    (experiment_id,) = {r["experiment_id"] for r in results.values()}
    # The page `prefeval demo` told the researcher to open, on this server.
    url = f"{mlflow_ui}/#/experiments/{experiment_id}/runs?workflowType=machine_learning&viewStateShareKey=prefeval"
    dom = rendered(chromium, url, grid_rows(len(results)), what="a row per participant")
    if os.environ.get(SCREENSHOT_VARIABLE):  # for a person to look at; a second browser run
        shot = chromium.screenshot(
            url, Path(os.environ[SCREENSHOT_VARIABLE]) / "mlflow-runs.png", budget_ms=UI_BUDGET_MS, window=(1600, 1000)
        )
        print(f"screenshot of the runs table: {shot}")
    assert "Send your first trace" not in dom  # the GenAI view of an experiment without traces
    shown = shown_rows(dom, results)
    # One row per participant, its current evaluation; no report row, no superseded run.
    assert sorted(shown) == sorted(results), f"runs in the table: {sorted(shown)}; DOM {len(dom)} characters"
    for participant, result in results.items():
        cells = shown[participant]
        # Rounded for display, to the digits `prefeval results` prints.
        assert cells["metrics.`alpha`"] == f"{result['alpha']:.6g}", participant
        assert cells["metrics.`beta`"] == f"{result['beta']:.6g}", participant
        assert cells["tags.`verdict`"] == result["verdict"], participant
    with sqlite3.connect(moved_demo / "prefeval.db") as c:
        (description,) = c.execute("SELECT description FROM studies").fetchone()
    assert description and html.escape(description, quote=False) in dom, "the study's description is the experiment's"


@pytest.mark.slow
def test_a_researcher_who_clicks_the_experiment_reaches_alpha_beta_and_the_verdict(moved_demo, mlflow_ui, chromium):
    """From MLflow's experiment list, as a fresh browser gets it: the experiment's link, then
    on the page it opens (GenAI mode, MLflow's default for a new browser) the description's
    link to the saved view. MLflow 3.18 takes columns from the browser or the address only,
    so that link is the way; the table MLflow opens by itself already holds the current runs."""
    results, superseded = demo_results(moved_demo), demo_results(moved_demo, current=False)
    assert superseded, "the fixture superseded no run"
    (experiment_id,) = {r["experiment_id"] for r in results.values()}
    experiments = rendered(chromium, f"{mlflow_ui}/#/experiments", has_text("thesis-sample · report"), what="the list")
    names = {text: href for href, text in links(experiments) if href.startswith("#/experiments/")}
    assert names["thesis-sample"] == f"#/experiments/{experiment_id}"
    assert "thesis-sample · report" in names  # the report: an experiment of its own
    landing = rendered(chromium, f"{mlflow_ui}/{names['thesis-sample']}", has_text(VIEW_LINK_TEXT), what="the link")
    (view,) = [href for href, text in links(landing) if text == VIEW_LINK_TEXT]
    dom = rendered(chromium, f"{mlflow_ui}/{view}", grid_rows(len(results)), what="the saved view's rows")
    headers = set(re.findall(r'role="columnheader"[^>]*col-id="([^"]+)"', dom))
    assert {"metrics.`alpha`", "metrics.`beta`", "tags.`verdict`", "tags.`metadata.condition`"} <= headers, headers
    assert sorted(shown_rows(dom, results)) == sorted(results)
    assert "prefeval: α, β and the verdict" in dom  # the saved view, named in the Views menu

    # The table MLflow opens without the view: its default columns, but the current runs only.
    plain = rendered(
        chromium, f"{mlflow_ui}/#/experiments/{experiment_id}/runs?workflowType=machine_learning",
        grid_rows(len(results)), what="the plain table's rows",
    )
    rows = shown_rows(plain, results)
    assert sorted(rows) == sorted(results), f"rows without the saved view: {sorted(rows)}"
    for participant, result in results.items():  # each run's colour chip: its verdict's
        assert rows[participant]["attributes.`Run Name`"].startswith(VERDICT_COLOURS[result["verdict"]])


@pytest.mark.slow
def test_the_saved_view_charts_alpha_against_beta_by_verdict(moved_demo, mlflow_ui, chromium):
    results = demo_results(moved_demo)
    (experiment_id,) = {r["experiment_id"] for r in results.values()}
    with sqlite3.connect(moved_demo / "mlflow.db") as c:
        (tag,) = c.execute(
            "SELECT value FROM experiment_tags WHERE experiment_id = ? AND key = ?", (int(experiment_id), VIEW_TAG)
        ).fetchone()
    (chart,) = json.loads(json.loads(tag)["state"])["compareRunCharts"]
    assert chart["type"] == "SCATTER" and (chart["xaxis"]["key"], chart["yaxis"]["key"]) == ("beta", "alpha")
    url = f"{mlflow_ui}/#/experiments/{experiment_id}/runs?workflowType=machine_learning&viewStateShareKey=prefeval"
    ready = f"{has_text('beta vs. alpha')} && document.querySelectorAll('path.point').length >= {len(results)}"
    dom = rendered(chromium, url + "&compareRunsMode=CHART", ready, what="the scatter card's points")
    assert "beta vs. alpha" in dom  # MLflow's own title of a scatter card
    # Plotly's points: one per current participant, filled with its verdict's colour.
    fills = re.findall(r'<path class="point[^"]*"[^>]*fill: rgb\((\d+), (\d+), (\d+)\)', dom)
    expected = sorted(VERDICT_COLOURS[r["verdict"]] for r in results.values())
    assert sorted("#" + "".join(f"{int(v):02x}" for v in rgb) for rgb in fills) == expected, fills
