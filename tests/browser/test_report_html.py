"""The study report opened in headless Chromium: it renders, shows the α figure and the verdict
table, and no image is broken (each image's naturalWidth, written into the DOM by a page script
the test adds to a copy of the report)."""

from __future__ import annotations

import re
from html import unescape

from tests.samples import invoke, submit_conditions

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
  });
  document.body.appendChild(out);
});
</script>"""


def test_the_html_report_renders_in_chromium(chromium, thesis_study, tmp_path):
    import json

    environ = thesis_study()
    submit_conditions(environ, tmp_path)
    out = tmp_path / "report"
    assert invoke(environ, "report", "thesis-sample", "--by", "condition", "--out", str(out)).exit_code == 0
    checked = tmp_path / "checked.html"  # a copy: the report itself carries no script
    checked.write_text((out / "report.html").read_text().replace("</body>", CHECK + "</body>"))
    dom = chromium.dump_dom(checked.as_uri(), budget_ms=5000)
    found = re.search(r'<pre id="browser-check">(.*?)</pre>', dom, re.S)
    assert found, "the page's check did not run: " + dom[-2000:]
    check = json.loads(unescape(found.group(1)))
    assert check["broken"] == [] and check["images"] >= 3 + 10  # three study figures, a figure per participant
    assert check["alpha_width"] > 300 and check["alpha_shown_width"] > 300  # decoded and laid out, not a sliver
    assert check["verdict_rows"] == 4  # study, one batch, conditions A and B
    assert check["page_overflow"] <= 0, "a table wider than the page at 1280 px"
    # Batch and run ids shown by their first 8 characters, the whole id on hover.
    assert check["short_ids"] and all(t == title[:8] + "…" for t, title in check["short_ids"])
    text = re.sub(r"<[^>]+>", " ", dom)
    assert "Study thesis-sample" in text and "adaptable" in text and "Fisher" in text

    screenshot = chromium.screenshot(checked.as_uri(), tmp_path / "report.png", window=(1280, 2000))
    assert screenshot.stat().st_size > 20_000  # a rendered page, not a blank one
