"""The results tables of README.md and docs/ are generated from the files of the runs behind them
(``sensorless-impedance docs-tables``): the checkout's blocks equal their sources, and an edited
number, in a block or in its source, is caught and named."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import pytest

from sensorless_impedance.analysis.tables import (
    BLOCKS,
    check_documents,
    render_block,
    update_documents,
)
from sensorless_impedance.cli import main

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def checkout(tmp_path):
    """A copy of the checkout's documents and their sources."""
    shutil.copy(ROOT / "README.md", tmp_path / "README.md")
    shutil.copytree(ROOT / "docs", tmp_path / "docs", ignore=shutil.ignore_patterns("*.png"))
    return tmp_path


def _block_text(path: Path, name: str) -> str:
    text = path.read_text(encoding="utf-8")
    start = text.index(BLOCKS[name].begin) + len(BLOCKS[name].begin)
    return text[start:text.index(BLOCKS[name].end, start)]


def test_every_generated_block_of_the_checkout_equals_its_source():
    assert check_documents(ROOT) == []


def test_every_block_is_used_and_the_readme_shows_the_experiment_and_the_mismatch():
    used = set()
    for path in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]:
        used |= {n for n in BLOCKS if BLOCKS[n].begin in path.read_text(encoding="utf-8")}
    assert used == set(BLOCKS)
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    for name in ("experiment-observers", "experiment-ekf-joints", "experiment-compliance",
                 "observer-comparison"):
        assert BLOCKS[name].begin in readme, name


def test_a_number_edited_in_a_block_is_caught_and_named(checkout):
    readme = checkout / "README.md"
    block = _block_text(readme, "experiment-compliance")
    number = re.search(r"\d+\.\d{3} mm", block).group(0)
    edited = block.replace(number, "9.999 mm" if number != "9.999 mm" else "9.998 mm", 1)
    readme.write_text(readme.read_text(encoding="utf-8").replace(block, edited), encoding="utf-8")
    stale = check_documents(checkout)
    assert stale == ["README.md: block experiment-compliance differs from "
                     "docs/results/experiment/metrics.json"]
    assert main(["docs-tables", "--check", "--root", str(checkout)]) == 1
    assert main(["docs-tables", "--root", str(checkout)]) == 0  # regenerated: back in sync
    assert check_documents(checkout) == []
    assert _block_text(readme, "experiment-compliance") == block


def test_a_number_changed_in_a_source_changes_its_tables(checkout):
    source = checkout / "docs" / "results" / "experiment" / "metrics.json"
    metrics = json.loads(source.read_text(encoding="utf-8"))
    old = metrics["observers"]["ekf_observer"]["mean_rmse"]
    metrics["observers"]["ekf_observer"]["mean_rmse"] = 0.5
    source.write_text(json.dumps(metrics), encoding="utf-8")
    stale = check_documents(checkout)
    assert "README.md: block experiment-observers differs from " \
           "docs/results/experiment/metrics.json" in stale
    assert "README.md: block experiment-ekf-joints differs from " \
           "docs/results/experiment/metrics.json" in stale
    assert not any("compliance" in s or "benchmark" in s for s in stale)  # other blocks equal
    update_documents(checkout)
    text = _block_text(checkout / "README.md", "experiment-ekf-joints")
    assert "0.5000 against" in text and "NOT met" in text and f"{old:.4f}" not in text


def test_a_source_that_lacks_a_field_is_an_error_naming_block_and_file(checkout):
    source = checkout / "docs" / "results" / "benchmark.json"
    data = json.loads(source.read_text(encoding="utf-8"))
    del data["p99_us"]
    source.write_text(json.dumps(data), encoding="utf-8")
    with pytest.raises(ValueError, match=r"block 'benchmark-loop': .*benchmark.json lacks"):
        render_block("benchmark-loop", checkout)
    assert main(["docs-tables", "--check", "--root", str(checkout)]) == 2


def test_an_unknown_block_or_a_missing_end_marker_is_an_error(checkout):
    doc = checkout / "docs" / "extra.md"
    doc.write_text("<!-- no-such-table:begin (generated) -->\n<!-- no-such-table:end -->\n")
    with pytest.raises(ValueError, match="unknown generated block 'no-such-table'"):
        check_documents(checkout)
    doc.write_text(BLOCKS["benchmark-loop"].begin + "\n| stale |\n")
    with pytest.raises(ValueError, match="'benchmark-loop' has no end marker"):
        update_documents(checkout)
