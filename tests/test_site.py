"""The static site (``leaderboard/site.py``): its structure, its links, and the committed page
in a real headless browser (Debian's chromium and chromium-driver, driven by selenium).

The browser tests skip when chromium, its driver or selenium is missing, except under CI
(``CI`` set), where a missing browser is a failure: ``.ci/run`` installs it.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
from pathlib import Path
from typing import Any

import pytest

from leaderboard.board import build_board
from leaderboard.publish import write_board
from leaderboard.records import MethodSpec, read_records
from leaderboard.site import (
    FIGURE_CAPTIONS,
    METRIC_DEFINITIONS,
    STATISTIC_DEFINITIONS,
    model_heading_slug,
    render_site,
    run_command,
)
from leaderboard.stats import METRIC_DIRECTIONS

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "leaderboard" / "results"
PAGE = ROOT / "leaderboard" / "site" / "index.html"
MODEL = ROOT / "docs" / "MODEL.md"


def _rec(suite: str, label: str, estimator: str, idx: int, noise: str, rmse: float) -> dict:
    return {
        "suite": suite,
        "split": "dev",
        "status": "ok",
        "message": None,
        "method": {"policy": "nav", "estimator": estimator, "estimator_kwargs": {},
                   "policy_kwargs": {}, "label": label},
        "episode": {"index": idx, "cell": {"noise": noise}, "seed_key": [0, idx, 0],
                    "reference": False},
        "metrics": {"rmse_robot": rmse, "success": 1.0, "outcome": "success"},
    }  # fmt: skip


def _toy_board() -> Any:
    recs = []
    for i in range(8):
        for noise, shift in (("medium", 0.0), ("high", 1.0)):
            idx = i + (0 if noise == "medium" else 8)
            recs.append(_rec("toy-v1", "nav(raw)", "raw", idx, noise, 2.0 + shift + 0.01 * i))
            recs.append(_rec("toy-v1", "nav(kalman)", "kalman", idx, noise, 1.0 + shift))
    return build_board(recs, n_boot=200)


# --------------------------------------------------------------------------- structure
def test_the_definitions_link_sections_that_exist_in_the_model_document() -> None:
    slugs = {
        model_heading_slug(line.lstrip("#"))
        for line in MODEL.read_text(encoding="utf-8").splitlines()
        if line.startswith("#")
    }
    sections = [sec for _, sec in METRIC_DEFINITIONS.values()]
    sections += [sec for _, _, sec in STATISTIC_DEFINITIONS]
    missing = sorted({s for s in sections if model_heading_slug(s) not in slugs})
    assert not missing, f"no heading in docs/MODEL.md for {missing}"
    assert model_heading_slug("7.5 The board's statistics") == "75-the-boards-statistics"


def test_every_metric_with_a_direction_is_defined_on_the_page() -> None:
    assert set(METRIC_DIRECTIONS) <= set(METRIC_DEFINITIONS)


def _summary_rows(page: str) -> dict[str, list[tuple[str, str]]]:
    """metric -> [(cell, the summary cell's HTML)] of the first summary on the page."""
    summary = page.split('<table class="summary">', 1)[1].split("</table>", 1)[0]
    out = {}
    for tr in re.findall(r"<tr>(.*?)</tr>", summary)[1:]:
        metric = re.search(r'href="#def-([^"]+)"', tr)
        assert metric is not None, tr
        out[metric.group(1)] = re.findall(r'<td data-cell="([^"]+)">(.*?)</td>', tr)
    return out


def test_the_summary_names_the_best_method_per_cell_with_its_paired_difference() -> None:
    rows = _summary_rows(render_site(_toy_board()))
    assert sorted(rows) == ["rmse_robot", "success"]
    assert [c for c, _ in rows["rmse_robot"]] == ["noise=medium", "noise=high"]
    rmse_high = rows["rmse_robot"][1][1]
    # kalman is below raw on every shared episode by 1 + 0.01 i (i = 0..7): the paired Δ of
    # the means is -1.035, and its CI excludes 0; no tie
    assert '<span class="best">nav(kalman)</span> 2 [2, 2]' in rmse_high
    assert "Δ vs nav(raw): -1.03 [" in rmse_high and "tied" not in rmse_high
    # success is 1 for both: one tie group holding every method, so no "best" is named
    assert rows["success"][0][1].startswith('<span class="best">all 2 tied</span>')


def test_tables_tag_rows_by_cell_for_the_filter() -> None:
    page = render_site(_toy_board())
    section = page.split('id="suite-toy-v1"', 1)[1]
    assert '<button type="button" data-cell="noise=high">' in section
    rows = re.findall(r'<tr(?: class="ref")? data-cell="([^"]+)"', section)
    assert set(rows) == {"noise=medium", "noise=high"}


def test_reproduction_figures_go_to_their_suite_with_a_caption(tmp_path: Path) -> None:
    fig = tmp_path / "fig2.png"
    fig.write_bytes((RESULTS / "figures" / "fig2.png").read_bytes())
    other = tmp_path / "mine.png"
    other.write_bytes(fig.read_bytes())
    recs = [_rec("paper-v3", "nav(raw)", "raw", i, "medium", 1.0 + i) for i in range(4)]
    page = render_site(build_board(recs, n_boot=50), [fig, other])
    paper = page.split('id="suite-paper-v3"', 1)[1].split("</section>", 1)[0]
    assert FIGURE_CAPTIONS["fig2"][1] in paper
    closing = page.split('<section id="figures">', 1)[1]
    assert "<figcaption>mine.png</figcaption>" in closing


def test_the_model_document_is_linked_relative_to_the_page(tmp_path: Path) -> None:
    page = render_site(_toy_board(), page_dir=ROOT / "leaderboard" / "site")
    assert 'href="../../docs/MODEL.md#71-path-and-positional-error"' in page
    assert "docs/MODEL.md (in the repository)" in render_site(_toy_board())


def _parse_method(command: str) -> MethodSpec:
    import shlex

    from leaderboard import cli

    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers()
    cli._add_run(sub)
    args = parser.parse_args(shlex.split(command)[1:])
    return cli._method(args)


def test_each_committed_methods_rerun_command_names_the_same_method() -> None:
    """The line the page prints, parsed by the real CLI, gives the records' method back."""
    methods = {}
    for r in read_records([RESULTS]).records:
        methods[(r["suite"], r["method"]["label"])] = r["method"]
    assert len(methods) > 10
    for (suite, _), m in sorted(methods.items()):
        cmd = run_command(m, suite, "dev")
        spec = _parse_method(cmd)
        want = MethodSpec.from_dict(m)
        assert spec.to_dict() == want.to_dict(), cmd
        assert f"--suite {suite} " in cmd


def test_board_refuses_to_write_without_being_told_where(tmp_path: Path) -> None:
    with pytest.raises(TypeError):
        write_board([RESULTS])  # type: ignore[call-arg]


# --------------------------------------------------------------------------- the browser
def _browser() -> Any:
    """A headless chromium at a 1280x800 viewport, or a skip (a failure under CI)."""
    chromium = shutil.which("chromium")
    driver = shutil.which("chromedriver")
    try:
        from selenium import webdriver
        from selenium.webdriver.chrome.options import Options
        from selenium.webdriver.chrome.service import Service
    except ImportError:
        webdriver = None  # type: ignore[assignment]
    if chromium is None or driver is None or webdriver is None:
        why = f"chromium {chromium}, chromedriver {driver}, selenium {webdriver is not None}"
        if os.environ.get("CI"):
            pytest.fail(f"CI must run the browser test: {why} (.ci/run installs them)")
        pytest.skip(f"no headless browser here: {why}")
    opts = Options()
    for a in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage"):
        opts.add_argument(a)
    opts.binary_location = chromium
    opts.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    d = webdriver.Chrome(service=Service(driver), options=opts)
    d.execute_cdp_cmd(
        "Emulation.setDeviceMetricsOverride",
        {"width": 1280, "height": 800, "deviceScaleFactor": 1, "mobile": False},
    )
    return d


@pytest.fixture(scope="module")
def browser() -> Any:
    d = _browser()
    try:
        d.get(PAGE.as_uri())
        yield d
    finally:
        d.quit()


def _committed_suites() -> list[str]:
    return sorted({r["suite"] for r in read_records([RESULTS]).records})


def test_the_page_loads_without_console_errors(browser: Any) -> None:
    errors = [e for e in browser.get_log("browser") if e["level"] in ("SEVERE", "WARNING")]
    assert not errors, errors
    assert browser.execute_script("return [innerWidth, innerHeight]") == [1280, 800]


def test_every_suite_has_its_section_summary_and_figures_rendered(browser: Any) -> None:
    for suite in _committed_suites():
        found = browser.execute_script(
            """
            var s = document.getElementById(arguments[0]);
            if (!s) { return null; }
            var imgs = Array.from(s.querySelectorAll("figure img"));
            return {summary: s.querySelectorAll("table.summary td .best").length,
                    images: imgs.length,
                    broken: imgs.filter(function (i) {
                        return !(i.complete && i.naturalWidth > 0); }).length,
                    nav: document.querySelectorAll('nav#top a[href="#' + arguments[0] + '"]')
                        .length};
            """,
            f"suite-{suite}",
        )
        assert found is not None, f"no section for {suite}"
        assert found["summary"] > 0, f"{suite}: empty summary"
        assert found["images"] >= 1 and found["broken"] == 0, (suite, found)
        assert found["nav"] == 1, suite
    for stem, (suite, _) in FIGURE_CAPTIONS.items():
        n = browser.execute_script(
            "return document.querySelectorAll('#suite-' + arguments[0] + ' figure.repro').length",
            suite,
        )
        assert n >= 3, f"{stem}: {suite} shows {n} reproduction figures"


def test_following_the_filters_link_shows_the_best_method_at_high_noise(browser: Any) -> None:
    browser.execute_script("window.scrollTo(0, 0)")
    browser.find_element("css selector", 'nav#top a[href="#suite-filters-v3"]').click()
    cell = browser.execute_script(
        """
        var td = document.querySelector(
            '#suite-filters-v3 table.summary td[data-cell="noise=high"]');
        var r = td.getBoundingClientRect();
        return {top: r.top, bottom: r.bottom, text: td.innerText,
                best: td.querySelector(".best").innerText};
        """
    )
    assert 0 <= cell["top"] and cell["bottom"] <= 800, cell
    assert cell["best"].startswith("nav("), cell
    ci = r"-?[\d.e+-]+ \[-?[\d.e+-]+, -?[\d.e+-]+\]"
    assert re.search(cell["best"].replace("(", r"\(").replace(")", r"\)") + " " + ci, cell["text"])
    assert re.search(r"Δ vs nav\([^)]*\): " + ci, cell["text"]), cell["text"]


def test_the_cell_filter_shows_one_cell_at_a_time(browser: Any) -> None:
    shown = browser.execute_script(
        """
        var s = document.getElementById("suite-filters-v3");
        s.querySelector('.cellfilter button[data-cell="noise=high"]').click();
        var rows = Array.from(s.querySelectorAll("table.sortable tr[data-cell]"));
        return rows.filter(function (r) { return r.offsetParent !== null; })
                   .map(function (r) { return r.dataset.cell; });
        """
    )
    assert shown and set(shown) == {"noise=high"}
