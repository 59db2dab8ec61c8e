"""``report all``: the page's numbers are the JSON's, and it opens in a real browser.

The browser test drives headless Chromium (Debian package ``chromium``,
installed by ``.ci/run`` when missing): no console error, every image
decoded, and a screenshot that is not blank.
"""

from __future__ import annotations

import base64
import html.parser
import json
import re
import os
import shutil
import subprocess

import numpy as np
import pytest

from qmsr_oracle import load_stats
from qmsr_oracle.reports._render import fmt as _f, pct as _pct
from qmsr_oracle.reports.full import full_report
from qmsr_oracle.cli import main
from tests.cachegen import build_arrays, write_h5_cache

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    rng = np.random.default_rng(77)
    arrays = build_arrays(rng, n_images=6, K=3, dim=10, n_queries=3, samples_per_image=2,
                          counts=rng.integers(4, 10, 6), split=False)
    root = tmp_path_factory.mktemp("report")
    path = write_h5_cache(root / "cache.h5", arrays)
    paths = full_report(load_stats(path), path, root / "out", shapley_budget=600.0)
    return paths


class _Cells(html.parser.HTMLParser):
    """``(data-key, text)`` of every tagged cell, and the ``src`` of every image."""

    def __init__(self):
        super().__init__()
        self.cells, self.images, self._key, self._text = [], [], None, []

    def handle_starttag(self, tag, attrs):
        attrs = dict(attrs)
        if tag == "td" and "data-key" in attrs:
            self._key, self._text = attrs["data-key"], []
            self._fmt = attrs.get("data-fmt")
        if tag == "img":
            self.images.append(attrs.get("src", ""))

    def handle_data(self, data):
        if self._key is not None:
            self._text.append(data)

    def handle_endtag(self, tag):
        if tag == "td" and self._key is not None:
            self.cells.append((self._key, "".join(self._text), self._fmt))
            self._key = None


def _at(data, key):
    for part in key.split("."):
        data = data[int(part)] if isinstance(data, list) else data[part]
    return data


def test_html_numbers_equal_the_json(report):
    data = json.loads(report["json"].read_text())
    parser = _Cells()
    parser.feed(report["html"].read_text())
    assert len(parser.cells) > 60
    sections = {key.split(".")[0] for key, _, _ in parser.cells}
    assert sections == {"baselines", "coverage", "removal", "shapley", "complementarity", "expert_use"}
    for key, text, unit in parser.cells:
        value = _at(data, key)
        if unit == "pct":
            shown = _pct(value)
        else:
            shown = str(value) if isinstance(value, int) and not isinstance(value, bool) else _f(value)
        assert text == shown, key
    # one unit per column: the gain coverage column is in percent only
    assert [u for k, _, u in parser.cells if k.endswith(".coverage")] == ["pct"] * len(data["coverage"]["solvers"])
    # and the JSON's numbers are the analyses' own (spot checks against the parts written alongside)
    assert data["baselines"] == json.loads((report["json"].parent / "baselines.json").read_text())
    assert data["shapley"]["method"] == "exact"
    assert sum(data["shapley"]["values"].values()) == pytest.approx(
        data["shapley"]["v_all"] - data["shapley"]["v_raw"], abs=1e-12)
    assert data["removal"]["unrestricted"]["full"] == data["shapley"]["v_all"]


def test_html_is_self_contained(report):
    text = report["html"].read_text()
    parser = _Cells()
    parser.feed(text)
    assert len(parser.images) == 6
    for src in parser.images:
        assert src.startswith("data:image/png;base64,")
        assert base64.b64decode(src.split(",", 1)[1]).startswith(PNG_MAGIC)
    assert not re.search(r"""(src|href)=["'](?!data:)""", text)  # nothing fetched from elsewhere
    for name in ("removal", "shapley", "complementarity", "use", "fig7", "coverage"):
        assert report[name].read_bytes().startswith(PNG_MAGIC)


def _chromium():
    for name in ("chromium", "chromium-browser", "google-chrome"):
        if shutil.which(name):
            return shutil.which(name)
    return None


def _headless(page, *extra, tmp_path):
    exe = _chromium()
    cmd = [exe, "--headless", "--no-sandbox", "--disable-gpu", "--enable-logging=stderr", "--v=0",
           f"--user-data-dir={tmp_path / 'profile'}", "--virtual-time-budget=5000", *extra, page.as_uri()]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=120)


def _console(stderr):
    return [line for line in stderr.splitlines() if ":CONSOLE" in line]


@pytest.mark.skipif(_chromium() is None and not os.environ.get("CI"),
                    reason="headless Chromium not installed (apt-get install chromium); under CI this fails")
def test_page_opens_in_headless_chromium(report, tmp_path):
    assert _chromium() is not None, "headless Chromium is missing (.ci/run installs the Debian package `chromium`)"
    # the console check itself detects errors (a page with one)
    broken = tmp_path / "broken.html"
    broken.write_text('<!DOCTYPE html><html><body><script>console.error("boom")</script></body></html>')
    assert any("boom" in line for line in _console(_headless(broken, "--dump-dom", tmp_path=tmp_path).stderr))
    res = _headless(report["html"], "--dump-dom", tmp_path=tmp_path)
    assert res.returncode == 0, res.stderr[-2000:]
    assert _console(res.stderr) == []
    loaded = re.search(r'data-images-loaded="(\d+)/(\d+)"', res.stdout)
    assert loaded and loaded.group(1) == loaded.group(2) == "6"
    shot = tmp_path / "shot.png"
    res = _headless(report["html"], f"--screenshot={shot}", "--window-size=1200,1800", tmp_path=tmp_path)
    assert shot.exists(), res.stderr[-2000:]
    import matplotlib.image

    pixels = matplotlib.image.imread(shot)[..., :3]
    assert pixels.shape[:2] == (1800, 1200)
    assert pixels.std() > 0.05  # text, tables and plots: far from a blank page
    assert (pixels.min(axis=2) < 0.5).mean() > 0.01  # some dark ink


def test_report_all_cli_writes_the_page(capsys, tmp_path):
    rng = np.random.default_rng(78)
    arrays = build_arrays(rng, n_images=3, K=2, dim=8, n_queries=2, samples_per_image=2, split=False)
    path = write_h5_cache(tmp_path / "c.h5", arrays)
    assert main(["report", "all", "--cache", str(path), "--out", str(tmp_path / "r"), "--quiet"]) == 0
    out = capsys.readouterr()
    data = json.loads((tmp_path / "r" / "report.json").read_text())
    # a short summary and the page's path, not the whole Markdown
    assert out.out.splitlines() == data["summary"]["text"] + [f"report: {tmp_path / 'r' / 'report.html'}"]
    assert len(out.out.splitlines()) <= 5 and "|" not in out.out
    assert (tmp_path / "r" / "report.html").read_text().startswith("<!DOCTYPE html>")
    assert set(data["complementarity"]) == {"exact", "surrogate"}


def test_report_all_shapley_on_the_removal_game_equals_a_standalone_run(capsys, tmp_path):
    """`--shapley-permutations N`: the report plays the removal's game (its subsets reused, none solved
    twice) and gets the standalone `analyze shapley --permutations N` values, bit for bit."""
    from qmsr_oracle.analyses import expert_shapley

    rng = np.random.default_rng(79)
    arrays = build_arrays(rng, n_images=4, K=3, dim=8, n_queries=3, samples_per_image=2, split=False)
    path = write_h5_cache(tmp_path / "c.h5", arrays)
    assert main(["report", "all", "--cache", str(path), "--split", "all", "--out", str(tmp_path / "r"),
                 "--shapley-permutations", "3", "--quiet"]) == 0
    capsys.readouterr()
    sh = json.loads((tmp_path / "r" / "report.json").read_text())["shapley"]
    alone = expert_shapley(load_stats(path), split="all", method="permutation", n_permutations=3).as_dict()
    assert sh["method"] == "permutation" and sh["n_permutations"] == 3
    assert sh["values"] == alone["values"] and sh["ci"] == alone["ci"]
    assert sh["subsets_shared"] == 2 ** 3  # K = 3: removal's curves visit every subset
    assert sh["search_solves"] == 0 < alone["search_solves"]


@pytest.mark.parametrize("argv, message", [
    (["report", "baselines", "--shapley-budget", "60"], "to `report all` only"),
    (["report", "all", "--shapley-permutations", "1"], "`--shapley-permutations` must be an integer >= 2"),
    (["report", "all", "--shapley-budget", "0"], "`--shapley-budget` must be a positive number"),
])
def test_report_shapley_flags_refuse_bad_use(capsys, tmp_path, argv, message):
    rng = np.random.default_rng(80)
    path = write_h5_cache(tmp_path / "c.h5", build_arrays(rng, n_images=2, K=2, dim=6, n_queries=2, split=False))
    assert main(argv + ["--cache", str(path), "--out", str(tmp_path / "r"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err
    assert not (tmp_path / "r" / "report.html").exists()


def test_report_all_takes_earlier_removal_and_coverage_results(capsys, tmp_path):
    """`--removal`/`--coverage`: the sections are the earlier runs' numbers, the Shapley values those of a
    standalone run (the removal's subsets seeded into the game); a result of another cache is refused."""
    from qmsr_oracle.analyses import expert_shapley

    rng = np.random.default_rng(81)
    arrays = build_arrays(rng, n_images=4, K=3, dim=8, n_queries=3, samples_per_image=2, split=False)
    path = write_h5_cache(tmp_path / "c.h5", arrays)
    other = write_h5_cache(tmp_path / "o.h5", build_arrays(np.random.default_rng(82), n_images=3, K=3, dim=8,
                                                             n_queries=2, split=False))
    e = tmp_path / "earlier"
    assert main(["analyze", "removal", "--cache", str(path), "--split", "all", "--out", str(e), "--quiet"]) == 0
    assert main(["report", "coverage", "--cache", str(path), "--split", "all", "--solvers", "exact,surrogate",
                 "--out", str(e), "--quiet"]) == 0
    capsys.readouterr()
    assert main(["report", "all", "--cache", str(path), "--split", "all", "--out", str(tmp_path / "r"),
                 "--removal", str(e / "removal.json"), "--coverage", str(e / "coverage.json"),
                 "--shapley-permutations", "3", "--quiet"]) == 0
    capsys.readouterr()
    data = json.loads((tmp_path / "r" / "report.json").read_text())
    rem = json.loads((e / "removal.json").read_text())
    assert data["removal"]["unrestricted"]["backward"] == rem["backward"]
    assert data["removal"]["single"]["forward"] == rem["single"]["forward"]
    assert data["coverage"] == json.loads((e / "coverage.json").read_text())
    assert (tmp_path / "r" / "coverage.png").read_bytes() == (e / "coverage.png").read_bytes()
    alone = expert_shapley(load_stats(path), split="all", method="permutation", n_permutations=3).as_dict()
    assert data["shapley"]["values"] == alone["values"] and data["shapley"]["ci"] == alone["ci"]
    assert data["shapley"]["subsets_shared"] > 2
    # another cache's result, a tampered value: one line, exit 2, no page
    assert main(["report", "all", "--cache", str(other), "--split", "all", "--out", str(tmp_path / "x"),
                 "--removal", str(e / "removal.json"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "`--removal`" in err[0] and "o.h5" in err[0], err
    rem["full"] += 1e-12
    (e / "removal.json").write_text(json.dumps(rem))
    assert main(["report", "all", "--cache", str(path), "--split", "all", "--out", str(tmp_path / "y"),
                 "--removal", str(e / "removal.json"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "v(all)" in err[0], err
    assert not (tmp_path / "x" / "report.html").exists() and not (tmp_path / "y" / "report.html").exists()


def _summary_data(harmful, rescued):
    comp = {"events": 40, "harmful_alone": harmful, "rescued": rescued,
            "rate": rescued / harmful if harmful else float("nan"), "per_expert": {}}
    return {"coverage": {"raw": {"ndcg@10": 0.4}, "solvers": {"exact": {
                "coverage": 0.98, "single": {"ndcg@10": 0.79}, "unrestricted": {"ndcg@10": 0.8}}}},
            "shapley": {"values": {"A": 0.1, "B": 0.3}}, "complementarity": {"exact": comp}}


def test_summary_sentence_on_rescue_with_and_without_harmful_events():
    from qmsr_oracle.reports.full import summary

    text = summary(_summary_data(4, 1))["text"]
    assert text[-1] == "Of the 4 expert events harmful alone, 1 (25.0%) are rescued in combination (exact targets)."
    assert "most valuable expert is B" in text[1]
    # no harmful event: say so, instead of "Of the 0 ... 0 (—) are rescued"
    text = summary(_summary_data(0, 0))["text"]
    assert text[-1] == "No expert event is harmful alone at its weight (40 events, exact targets), so there is nothing to rescue."
