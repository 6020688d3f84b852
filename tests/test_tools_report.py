"""analyze_bag's HTML report (issue 17 item 4b), opened in a real headless browser.

A synthetic bag with a known plan and known errors (tests/test_tools_analysis.py's writer) goes
through ``scripts/analyze_bag.py --plot --json``; the report.html it writes next to the PNG is
loaded from disk by Debian's chromium (/usr/bin/chromium, driven by playwright, a new empty
profile, no network features) and checked as rendered: every number of the summary table equals
the summary JSON's (the exact value in ``data-value``, the shown text to its 6 digits), the table
holds every number of the JSON and no other, the known offsets of the synthetic run show as
written, every image loaded (``naturalWidth > 0``); a full-page screenshot is written and checked
for content. The browser is required: without it the test fails and says how to install it.
"""

from __future__ import annotations

import json
import math
import re
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from test_tools_analysis import OFFSET_RAD, write_bag

from purpose_tools import analyze_bag

REPO = Path(__file__).resolve().parents[1]
CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync"]
BROWSER_TIMEOUT_MS = 120_000  # launch and load on a loaded 2-core machine


def flatten(value: Any, key: str = "") -> dict[str, Any]:
    """Every leaf of the JSON by its path: ``a.b`` for nested objects, ``a[i]`` for list entries."""
    if isinstance(value, dict):
        out: dict[str, Any] = {}
        for k, v in value.items():
            out |= flatten(v, f"{key}.{k}" if key else k)
        return out
    if isinstance(value, list):
        out = {}
        for i, v in enumerate(value):
            out |= flatten(v, f"{key}[{i}]")
        return out
    return {key: value}


@pytest.fixture(scope="module")
def synthetic_bag(tmp_path_factory: pytest.TempPathFactory) -> Path:
    bag = tmp_path_factory.mktemp("report") / "bag"
    write_bag(bag)
    return bag


@pytest.fixture(scope="module")
def analysed(synthetic_bag: Path) -> Path:
    out = synthetic_bag.parent / "out"
    out.mkdir()
    proc = subprocess.run(
        [sys.executable, str(REPO / "scripts" / "analyze_bag.py"), str(synthetic_bag), "--plot",
         str(out / "analysis.png"), "--json", str(out / "metrics.json")],
        cwd=REPO, capture_output=True, text=True, timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    assert f"report: {out / 'report.html'}" in proc.stdout
    return out


@pytest.fixture
def quick_plot(monkeypatch: pytest.MonkeyPatch) -> None:
    """analyze_bag's figure as a stub file: these tests check where the outputs go (the real
    figure, ~5 s to draw, is checked above and in test_tools_analysis)."""

    def stub(rec: Any, metrics: Any, out: Path) -> None:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_bytes(b"\x89PNG\r\n\x1a\n")

    monkeypatch.setattr(analyze_bag, "plot", stub)


def _browser_page_facts(page_path: Path, screenshot: Path) -> dict[str, Any]:
    if not CHROMIUM.is_file():
        pytest.fail(f"{CHROMIUM} is missing: apt-get install -y chromium chromium-driver (.ci/run does)")
    from playwright.sync_api import sync_playwright

    with tempfile.TemporaryDirectory(prefix="purpose_chromium_") as profile, sync_playwright() as pw:
        ctx = pw.chromium.launch_persistent_context(
            profile, executable_path=str(CHROMIUM), headless=True, args=CHROMIUM_FLAGS,
            viewport={"width": 1400, "height": 900}, timeout=BROWSER_TIMEOUT_MS,
        )
        try:
            page = ctx.new_page()
            page.goto(page_path.resolve().as_uri(), wait_until="load", timeout=BROWSER_TIMEOUT_MS)
            facts = page.evaluate("""() => ({
                title: document.title,
                images: Array.from(document.images).map(i => ({src: i.getAttribute('src'), complete: i.complete,
                                                               width: i.naturalWidth, height: i.naturalHeight})),
                cells: Array.from(document.querySelectorAll('#summary td[data-key]')).map(td => ({
                    key: td.dataset.key, value: td.dataset.value ?? null, text: td.innerText.trim(),
                    cls: td.className})),
                rows: document.querySelectorAll('#summary tbody tr').length,
            })""")
            page.screenshot(path=str(screenshot), full_page=True)
        finally:
            ctx.close()
    return facts


def test_the_report_in_a_real_browser_shows_the_json_numbers_and_its_figure(analysed: Path) -> None:
    metrics = json.loads((analysed / "metrics.json").read_text())
    shot = analysed / "report_screenshot.png"
    facts = _browser_page_facts(analysed / "report.html", shot)

    assert "task strong" in facts["title"]
    # The figure: linked relative to the page, loaded by the browser.
    assert [i["src"] for i in facts["images"]] == ["analysis.png"], facts["images"]
    for img in facts["images"]:
        assert img["complete"] and img["width"] > 0 and img["height"] > 0, img

    expected = flatten(metrics)
    cells = {c["key"]: c for c in facts["cells"]}
    assert len(cells) == len(facts["cells"]), "a key shown twice"
    assert set(cells) == set(expected), (set(cells) ^ set(expected))
    numbers = 0
    for key, want in expected.items():
        cell = cells[key]
        if want is None:
            assert cell["text"] == "n/a" and cell["value"] == "null", (key, cell)
        elif isinstance(want, bool):
            assert cell["value"] == str(want).lower(), (key, cell)
        elif isinstance(want, int | float):
            numbers += 1
            assert float(cell["value"]) == want, (key, cell, want)  # exact
            shown = float(cell["text"])
            assert math.isclose(shown, want, rel_tol=1e-5, abs_tol=1e-12), (key, cell["text"], want)
        else:
            assert cell["text"] == str(want), (key, cell, want)
    assert numbers >= 30, numbers
    # The synthetic run's known values as the reader sees them: measured = planned + the offset.
    for j, off in enumerate(np.abs(OFFSET_RAD)):
        assert math.isclose(float(cells[f"tracking_rms_rad[{j}]"]["text"]), off, abs_tol=1e-9)
    assert cells["task"]["text"] == "strong"
    assert cells["torque_feedforward.peak_abs_nm[0]"]["text"] == "15"  # tau1 = 10 + 5 t on [0, 1]

    # The screenshot: a PNG of the whole page (taller than the window: table and figure), not blank.
    from PIL import Image

    with Image.open(shot) as im:
        assert im.format == "PNG" and im.width >= 1000 and im.height > 900, (im.size, im.format)
        gray = np.asarray(im.convert("L"), dtype=float)
    assert (gray < 200).mean() > 0.03, "the screenshot is almost blank"


def test_report_without_plot_draws_the_figure_next_to_it_and_no_report_writes_none(
        synthetic_bag: Path, tmp_path: Path, quick_plot: None) -> None:
    page = tmp_path / "rep" / "r.html"
    assert analyze_bag.main([str(synthetic_bag), "--report", str(page)]) == 0
    text = page.read_text()
    assert (tmp_path / "rep" / "analysis.png").is_file()
    assert 'src="analysis.png"' in text and 'id="summary"' in text
    only = tmp_path / "only"
    assert analyze_bag.main([str(synthetic_bag), "--plot", str(only / "fig.png"), "--no-report"]) == 0
    assert sorted(p.name for p in only.iterdir()) == ["fig.png"]
    both = tmp_path / "both"
    assert analyze_bag.main([str(synthetic_bag), "--plot", str(both / "figs" / "a.png"), "--report",
                             str(both / "page.html")]) == 0
    assert 'src="figs/a.png"' in (both / "page.html").read_text()  # relative to the page


def test_an_unwritable_report_is_a_clear_error(synthetic_bag: Path, tmp_path: Path, quick_plot: None,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert analyze_bag.main([str(synthetic_bag), "--report", str(blocker / "sub" / "report.html")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: cannot write the output:") and "Traceback" not in err


def test_the_page_escapes_text_and_keys_every_leaf(tmp_path: Path) -> None:
    from purpose_tools import report

    metrics = {"task": "<script>alert(1)</script>", "n_plans_in_bag": 2, "settling_time_s": None,
               "torque_command": {"peak_abs_nm": [1.0, None, 0.1 + 0.2], "rms_all_nm": 1e-20}}
    page = report.write_report(tmp_path / "a" / "r.html", metrics, [tmp_path / "figs" / "x y.png"])
    text = page.read_text()
    assert "<script>" not in text and "&lt;script&gt;" in text
    assert 'src="../figs/x%20y.png"' in text
    cells = dict(re.findall(r'data-key="([^"]+)" data-value="([^"]*)"', text))
    assert cells == {"n_plans_in_bag": "2", "settling_time_s": "null", "torque_command.peak_abs_nm[0]": "1.0",
                     "torque_command.peak_abs_nm[1]": "null", "torque_command.peak_abs_nm[2]": "0.30000000000000004",
                     "torque_command.rms_all_nm": "1e-20"}
    assert ">0.3</td>" in text and ">1e-20</td>" in text
