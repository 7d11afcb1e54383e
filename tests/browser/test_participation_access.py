"""The study app by keyboard alone, on a phone and at 200 % zoom, in a real browser: every stage
(consent, instructions, practice, the episode, a comparison question, completion) is done with
Tab, Enter, the arrow keys and the choice keys; at each, at 390 CSS px wide (a phone) and at
640 px with 2 device pixels each (a 1280 px window at 200 % zoom), nothing is wider than the
window, the grid and every control are on screen, Tab reaches every control with a visible
focus ring, and each control has a name.

Screenshots of each page are made on the way (docs/participation.md shows them):
``PREFEVAL_TEST_SCREENSHOTS=docs/images`` writes them there as participation-*.png."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
import yaml

from service.studies import create_study, parse_study
from tests.browser.devtools import DevTools
from tests.samples import STUDY_FILE, THESIS, THESIS_SETS, make_settings, serving

P01 = THESIS_SETS[0]["trajectories"][0]["actions"]
KEYS = {"Up": "ArrowUp", "Down": "ArrowDown", "Left": "ArrowLeft", "Right": "ArrowRight", "Stay": "."}
VIEWS = {"phone": (390, 844, 1.0, True), "zoom 200%": (640, 800, 2.0, False)}
DESKTOP = (900, 760, 1.0, False)
"""The screenshots' window."""
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"

CONTROLS = """[...document.querySelectorAll('main button, main a[href], main input, main select, main textarea')]
  .filter(e => !e.disabled && e.getClientRects().length && !e.closest('[hidden]'))"""
NAME = "(e => (e.getAttribute('aria-label') || e.textContent || '').trim() + '#' + (e.id || e.dataset.action || ''))"
LAYOUT = f"""(width => {{
  const root = document.documentElement;
  const off = e => {{
    const r = e.getBoundingClientRect();
    return r.width <= 0 || r.height <= 0 || r.left < 0 || r.right > width;
  }};
  const controls = {CONTROLS};
  const grid = document.getElementById('grid');
  const gridShown = !!grid && !grid.hidden && !grid.closest('[hidden]') && grid.getClientRects().length > 0;
  const cells = gridShown ? [...grid.children] : [];
  return {{
    // A phone's browser widens its layout viewport to fit content that is too wide: compared
    // with the window's own width, not with innerWidth.
    overflow: Math.max(root.scrollWidth, window.innerWidth) - width,
    offscreen: controls.filter(off).map({NAME}),
    grid: gridShown ? (off(grid) || cells.some(off) ? 'off screen' : 'shown') : 'none',
    unnamed: controls.filter(e => !{NAME}(e).split('#')[0]).map(e => e.outerHTML),
    controls: controls.length,
  }};
}})"""


@pytest.fixture
def browser(chromium):
    tools = DevTools(chromium.binary)
    yield tools
    tools.close()


def check_layout(browser: DevTools, stage: str, *, grid: bool) -> None:
    """At each view: no horizontal scroll, the grid and every control on screen and named."""
    for view, (width, height, scale, mobile) in VIEWS.items():
        browser.viewport(width, height, scale=scale, mobile=mobile)
        found = browser.evaluate(f"{LAYOUT}({width})")
        where = f"{stage} at {view}"
        assert found["overflow"] <= 0, f"{where}: {found['overflow']} px wider than the window"
        assert found["offscreen"] == [], f"{where}: controls off screen {found['offscreen']}"
        assert found["unnamed"] == [], f"{where}: controls without a name {found['unnamed']}"
        assert found["grid"] == ("shown" if grid else "none"), f"{where}: grid {found['grid']}"
        assert found["controls"] >= 1, where


def check_tab_order(browser: DevTools, stage: str) -> None:
    """Tab from the top of the page reaches every control, each with a visible focus ring."""
    wanted = set(browser.evaluate(f"{CONTROLS}.map({NAME})"))
    browser.evaluate("document.activeElement && document.activeElement.blur()")
    reached, ring = [], []
    for _ in range(len(wanted) + 3):
        browser.press("Tab")
        reached.append(browser.evaluate(f"{NAME}(document.activeElement)"))
        ring.append(browser.evaluate(
            "(s => s.outlineStyle !== 'none' && parseFloat(s.outlineWidth) >= 2)"
            "(getComputedStyle(document.activeElement))"
        ))
    got = set(reached) & wanted
    assert got == wanted, f"{stage}: Tab never reaches {sorted(wanted - got)} (reached {reached})"
    assert all(r for r, n in zip(ring, reached, strict=True) if n in wanted), f"{stage}: a focus without its ring"


def focus_and_enter(browser: DevTools, element_id: str) -> None:
    """Tab until ``element_id`` has the focus, then Enter: as a keyboard user does."""
    browser.evaluate("document.activeElement && document.activeElement.blur()")
    for _ in range(20):
        browser.press("Tab")
        if browser.evaluate("document.activeElement.id") == element_id:
            browser.press("Enter")
            return
    raise AssertionError(f"Tab never reached #{element_id}")


def test_every_stage_by_keyboard_on_a_phone_and_at_200_percent(browser, tmp_path, templates):
    from service.api import create_app
    from service.store.db import Database

    settings, _ = make_settings(tmp_path, PREFEVAL_DATABASE_URL=templates.sqlite(tmp_path / "prefeval.db"))
    db = Database(settings)
    data = {**yaml.safe_load(STUDY_FILE.read_text()), "learner": "both", "seed_ensemble": 1,
            "comparisons": {"ensemble": 3, "iterations": 100}, "participation": {
        "mode": "open", "id_parameter": "PROLIFIC_PID",
        "consent": "You are invited to take part in a study of how people collect coins. It takes about "
                   "five minutes. Your moves and their timing are recorded under your Prolific id; you may "
                   "stop at any time.",
        "instructions": "Collect coins and bring them back to the base B. Move with the arrow keys or the "
                        "buttons; '.' or Stay waits a step. You have 4 steps.",
        "practice": True, "demonstrations": 1, "comparisons": 1,
        "completion_url": "https://example.org/done?cc={code}",
    }}
    create_study(db, parse_study(data, base_dir=THESIS))
    shots = Path(os.environ.get("PREFEVAL_TEST_SCREENSHOTS") or tmp_path)
    shots.mkdir(parents=True, exist_ok=True)

    def screenshot(name: str) -> None:
        width, height, scale, mobile = DESKTOP
        browser.viewport(width, height, scale=scale, mobile=mobile)
        png = browser.screenshot()
        assert png.startswith(PNG_SIGNATURE) and len(png) > 2000, name
        (shots / f"participation-{name}.png").write_bytes(png)

    def stage(name: str) -> None:
        browser.wait(f"document.body.dataset.stage === {json.dumps(name)}", what=f"the {name} stage")

    with serving(create_app(settings)) as base:
        browser.navigate(f"{base}/participate/thesis-sample?PROLIFIC_PID=P01")
        stage("consent")
        check_layout(browser, "consent", grid=False)
        check_tab_order(browser, "consent")
        screenshot("consent")
        focus_and_enter(browser, "accept")

        stage("instructions")
        check_layout(browser, "instructions", grid=False)
        check_tab_order(browser, "instructions")
        screenshot("instructions")
        focus_and_enter(browser, "instructions-done")

        stage("practice")
        check_layout(browser, "practice", grid=True)
        check_tab_order(browser, "practice")
        browser.press(KEYS["Down"])  # a step taken: the grid and the status line as a participant sees them
        screenshot("playing")
        for action in ("Up", "Stay", "Stay"):
            browser.press(KEYS[action])

        stage("demonstrations")
        check_layout(browser, "demonstrations", grid=True)
        for action in P01:
            browser.press(KEYS[action])

        browser.wait("document.body.dataset.stage === 'comparisons' && document.body.dataset.query === '1'",
                     what="the comparison question")
        check_layout(browser, "comparison", grid=False)
        check_tab_order(browser, "comparison")
        browser.evaluate("document.activeElement.blur(); document.getElementById('replay').click()")  # from the start
        browser.wait("document.getElementById('compare-step').textContent === 'Step 2'", what="two steps shown")
        screenshot("comparison")
        browser.press("ArrowLeft")  # left is better

        browser.wait("document.body.dataset.stage === 'finished'", what="the completion page")
        check_layout(browser, "completion", grid=False)
        check_tab_order(browser, "completion")
        screenshot("completion")
    db.dispose()
