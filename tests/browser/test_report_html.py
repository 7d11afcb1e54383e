"""The study report opened in headless Chromium: it renders, shows the α figure and the verdict
table, and no image is broken (each image's naturalWidth, written into the DOM by a page script
the test adds to a copy of the report); at 200 simulated participants its header counts, a
participant figure of each verdict, and a page no wider than 1,280 px.

PREFEVAL_DOCS_IMAGES=1 also writes the 200-participant report's screenshot to docs/images/."""

from __future__ import annotations

import json
import os
import re
import shutil
from html import unescape

from tests.samples import ROOT, invoke, simulated_study, submit_conditions

DOCS_IMAGES = bool(os.environ.get("PREFEVAL_DOCS_IMAGES"))  # read here: thesis_study unsets PREFEVAL_*

CHECK = """<script>
window.addEventListener("load", () => {
  const images = [...document.images];
  const broken = images.filter(i => !i.complete || i.naturalWidth === 0).map(i => i.alt);
  const alpha = document.querySelector("#figure-alpha_by_group img");
  const out = document.createElement("pre");
  out.id = "browser-check";
  out.textContent = JSON.stringify({
    images: images.length, broken: broken,
    alpha_width: alpha ? alpha.naturalWidth : 0, alpha_shown_width: alpha ? alpha.getBoundingClientRect().width : 0,
    verdict_rows: document.querySelectorAll("#groups tbody tr").length,
    page_overflow: document.documentElement.scrollWidth - window.innerWidth,
    short_ids: [...document.querySelectorAll("#participants code[title]")].map(c => [c.textContent, c.title]),
    counts: Object.fromEntries([...document.querySelectorAll("#counts tr")].map(
      r => [r.querySelector("th").textContent, r.querySelector("td").textContent])),
    figures: [...document.querySelectorAll("figure[id^=figure-]")].map(f => f.id),
    participant_figures: [...document.querySelectorAll(".participants figcaption")].map(c => c.textContent),
    participant_scales: [...document.querySelectorAll(".participants img")].map(
      i => i.getBoundingClientRect().width / i.naturalWidth),
    run_links: (document.querySelector("#run-links") || {}).textContent,
  });
  document.body.appendChild(out);
});
</script>"""


def checked_in_chromium(chromium, report, tmp_path) -> tuple[dict, str, object]:
    """(what the page's check found, the DOM, the copy of the report with the check in it)."""
    checked = tmp_path / "checked.html"  # a copy: the report itself carries no script
    checked.write_text((report / "report.html").read_text().replace("</body>", CHECK + "</body>"))
    dom = chromium.dump_dom(checked.as_uri(), budget_ms=5000)
    found = re.search(r'<pre id="browser-check">(.*?)</pre>', dom, re.S)
    assert found, "the page's check did not run: " + dom[-2000:]
    return json.loads(unescape(found.group(1))), dom, checked


def test_the_html_report_renders_in_chromium(chromium, thesis_study, tmp_path):
    environ = thesis_study()
    submit_conditions(environ, tmp_path)
    out = tmp_path / "report"
    assert invoke(environ, "report", "thesis-sample", "--by", "condition", "--out", str(out)).exit_code == 0
    check, dom, checked = checked_in_chromium(chromium, out, tmp_path)
    assert check["broken"] == [] and check["images"] >= 3 + 10  # three study figures, a figure per participant
    assert check["alpha_width"] > 300 and check["alpha_shown_width"] > 300  # decoded and laid out, not a sliver
    assert check["verdict_rows"] == 4  # study, one batch, conditions A and B
    assert check["page_overflow"] <= 0, "a table wider than the page at 1280 px"
    # Participant figures at their own resolution at 1,280 px: their 8-9 px text stays readable.
    assert check["participant_scales"] and min(check["participant_scales"]) > 0.99, check["participant_scales"]
    # Batch and run ids shown by their first 8 characters, the whole id on hover.
    assert check["short_ids"] and all(t == title[:8] + "…" for t, title in check["short_ids"])
    text = re.sub(r"<[^>]+>", " ", dom)
    assert "Study thesis-sample" in text and "adaptable" in text and "Fisher" in text

    screenshot = chromium.screenshot(checked.as_uri(), tmp_path / "report.png", window=(1280, 2000))
    assert screenshot.stat().st_size > 20_000  # a rendered page, not a blank one


def test_a_200_participant_simulated_study_reads_in_chromium(chromium, thesis_study, tmp_path):
    environ = thesis_study()
    sets = simulated_study(environ)
    left_out = sets[-1].participant
    assert invoke(environ, "participant", "exclude", "thesis-sample", left_out, "--reason", "test").exit_code == 0
    out = tmp_path / "report"
    made = invoke(environ, "report", "thesis-sample", "--by", "teacher", "--by", "expected_verdict", "--out", str(out))
    assert made.exit_code == 0, made.output
    rows = [json.loads(line) for line in
            invoke(environ, "results", "thesis-sample", "--format", "jsonl").stdout.splitlines()]
    analysed = [r for r in rows if r["participant"] != left_out]
    assert len(analysed) == len(sets) - 1 >= 150
    check, _, checked = checked_in_chromium(chromium, out, tmp_path)

    n = len(analysed)
    converged = sum(bool(r["converged"]) for r in analysed)
    as_expected = sum(r["verdict"] == r["metadata"]["expected_verdict"] for r in analysed)
    assert check["counts"] == {
        "participants": f"{n}", "converged": f"{converged} of {n}", "excluded from the analysis": "1",
        "verdicts as expected (simulated participants)": f"{as_expected} of {n}",
    }
    # The α and verdict figures of each --by key, the training curves once.
    assert check["figures"] == [
        "figure-alpha_by_group", "figure-verdict_counts", "figure-alpha_by_group-expected_verdict",
        "figure-verdict_counts-expected_verdict", "figure-training_curves",
    ]
    verdict_of = {r["participant"]: r["verdict"] for r in analysed}
    assert {verdict_of[p] for p in check["participant_figures"]} == set(verdict_of.values())
    assert check["broken"] == [] and check["page_overflow"] <= 0, "a table wider than the page at 1280 px"
    assert "prefeval ui thesis-sample" in check["run_links"]  # a local store: how to get links

    screenshot = chromium.screenshot(checked.as_uri(), tmp_path / "report.png", window=(1280, 1700))
    assert screenshot.stat().st_size > 20_000
    if DOCS_IMAGES:
        report = chromium.screenshot((out / "report.html").as_uri(), tmp_path / "docs.png", window=(1280, 1700))
        shutil.copyfile(report, ROOT / "docs" / "images" / "report_simulated_200.png")
