"""report.html in a real browser: headless Chromium loads the page of a short experiment, and the
page shows its title, a metric, its tables and its figures (no broken image), also in a
screenshot. Negative controls: a page with a corrupted image is reported broken, and a page
without figures has no figure-coloured region in its screenshot.

Without Chromium the browser tests skip saying how to install it (under CI a skip fails;
.ci/run installs it from Debian's packages).
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from sensorless_impedance.analysis.report import FIGURES
from sensorless_impedance.analysis.report_html import REPORT_NAME, write_report_html

#: How to get a browser, in the skip message.
INSTALL = ("no Chromium found (chromium, chromium-browser, google-chrome on PATH, or "
           "$CHROMIUM): install Debian's package with `apt-get install -y chromium` (as root; "
           ".ci/run does it)")
_BROWSER_TIMEOUT_S = 120.0


def chromium() -> str | None:
    """The Chromium executable: $CHROMIUM, else the first on PATH."""
    given = os.environ.get("CHROMIUM")
    if given:
        return given
    for name in ("chromium", "chromium-browser", "google-chrome"):
        found = shutil.which(name)
        if found:
            return found
    return None


def _browse(page: Path, *args: str) -> subprocess.CompletedProcess:
    browser = chromium()
    if browser is None:
        pytest.skip(INSTALL)
    command = [browser, "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars",
               "--virtual-time-budget=10000", f"--user-data-dir={page.parent / 'profile'}",
               *args, page.resolve().as_uri()]
    result = subprocess.run(command, capture_output=True, text=True,
                            timeout=_BROWSER_TIMEOUT_S, check=False)
    assert result.returncode == 0, result.stderr[-2000:]
    return result


def _dom(page: Path) -> str:
    return _browse(page, "--dump-dom").stdout


def _screenshot(page: Path, height: int) -> np.ndarray:
    from PIL import Image

    shot = page.parent / f"{page.stem}.png"
    _browse(page, f"--screenshot={shot}", f"--window-size=1200,{height}")
    return np.asarray(Image.open(shot).convert("RGB")).astype(int)


def _coloured_rows(image: np.ndarray) -> np.ndarray:
    """Rows of the screenshot holding saturated pixels (plot lines, rendered arrows): the
    page's own text and tables are black, grey and white."""
    saturation = image.max(axis=2) - image.min(axis=2)
    return np.flatnonzero((saturation > 80).sum(axis=1) >= 3)


@pytest.fixture(scope="module")
def experiment(tmp_path_factory):
    """A short push_hold experiment with its animation: its folder and metrics."""
    from sensorless_impedance.studies.experiment import run_experiment

    out = tmp_path_factory.mktemp("experiment")
    metrics = run_experiment("push_hold", duration=1.6, out_dir=out, progress=False,
                             render_dir=out / "render")
    return out, metrics


def test_the_experiment_writes_a_self_contained_report(experiment):
    out, metrics = experiment
    text = (out / REPORT_NAME).read_text()
    assert str(out / REPORT_NAME) in metrics["files"]
    # Every image is inline and nothing is fetched: readable offline.
    sources = re.findall(r'<img [^>]*src="([^"]*)"', text)
    assert len(sources) == len(FIGURES) + (1 if metrics["render"]["gif"] else 0)
    assert all(s.startswith(("data:image/png;base64,", "data:image/gif;base64,"))
               for s in sources)
    assert not re.search(r'(src|href)="(https?:|file:|//)', text)
    assert "sensorless-impedance experiment --scenario push_hold --duration 1.6" in text
    assert "controller:" in text and "stiffness" in text  # the configuration


def test_chromium_renders_the_title_a_metric_the_tables_and_every_figure(experiment):
    out, metrics = experiment
    page = out / REPORT_NAME
    dom = _dom(page)
    body = re.search(r"<body([^>]*)>", dom).group(1)
    assert 'data-broken-images=""' in body, body
    images = len(FIGURES) + (1 if metrics["render"]["gif"] else 0)
    assert f'data-images="{images}"' in body, body
    assert "<title>sensorless_impedance experiment: push_hold</title>" in dom
    mean_rmse = f"{metrics['observers']['ekf_observer']['mean_rmse']:.4f}"
    assert f"<td>{mean_rmse}</td>" in dom
    assert dom.count("<table>") >= 4

    image = _screenshot(page, 2400)
    assert image.shape[1] == 1200
    rows = _coloured_rows(image)
    # The animation and the figures below the tables: coloured over several hundred rows.
    assert len(rows) > 400, len(rows)
    # The title at the top: dark text on white in the first rows.
    assert (image[:80] < 100).all(axis=2).sum() > 200


def test_a_corrupted_figure_is_reported_and_a_page_without_figures_shows_none(experiment,
                                                                              tmp_path):
    out, metrics = experiment
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / FIGURES[0]).write_bytes(b"\x89PNG\r\n\x1a\n not a png")
    write_report_html(broken, metrics, title="broken", command=["true"])
    body = re.search(r"<body([^>]*)>", _dom(broken / REPORT_NAME)).group(1)
    assert f'data-broken-images="{FIGURES[0]}"' in body, body

    bare = tmp_path / "bare"
    write_report_html(bare, metrics, title="no figures", command=["true"])
    assert len(_coloured_rows(_screenshot(bare / REPORT_NAME, 2400))) < 20


def test_analyze_writes_the_report_of_any_bag_with_its_configuration(experiment, tmp_path):
    from sensorless_impedance import cli

    out, metrics = experiment
    assert cli.main(["analyze", str(out / "bag"), "--out", str(tmp_path)]) == 0
    text = (tmp_path / REPORT_NAME).read_text()
    assert f"sensorless-impedance analyze {out / 'bag'} --out {tmp_path}" in text
    # The configuration comes from the bag's metadata record: the experiment's, unchanged.
    experiment_page = (out / REPORT_NAME).read_text()
    config = experiment_page.split("<h2>Configuration</h2>")[1]
    assert config and config in text
    assert text.count("data:image/png;base64,") == len(FIGURES)
