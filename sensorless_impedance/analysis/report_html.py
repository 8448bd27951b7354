"""One page per run: ``report.html``, self-contained and readable offline.

:func:`write_report_html` writes, next to the figures of :mod:`.report`, a single HTML file
with everything inside it (no network, no other file): the title, the command that reproduces
the run, the metrics tables (per observer: its mean RMSE, max nRMSE and delay over the joints
and its wrench RMSE, then RMSE, nRMSE, delay and peak per joint; the compliance during the
holds, expected F/K against actual; the run's timing), the rendered animation and the figures
as base64 ``data:`` images, and the run's configuration (the YAML stored in the bag).

Units as in :func:`.report.analyze_bag`: torques [Nm], forces [N], delays [ms], displacements
[mm] or rotations [mrad]. Each image carries ``alt`` text naming its file; an image that the
browser cannot decode is listed in the page's ``data-broken-images`` attribute of ``<body>``
(an inline script fills it once the page has loaded), so a reader sees what is missing.
"""

from __future__ import annotations

import base64
import html
import json
import shlex
from pathlib import Path

from .report import FIGURES, WRENCH_AXES

REPORT_NAME = "report.html"

_STYLE = """
body { font-family: sans-serif; margin: 2em auto; padding: 0 1.5em; max-width: 1100px; }
h1 { font-size: 1.6em; } h2 { font-size: 1.25em; margin-top: 1.6em; }
table { border-collapse: collapse; margin: 0.5em 0 1em; font-size: 0.92em; }
th, td { border: 1px solid #bbb; padding: 3px 8px; text-align: right; }
th:first-child, td:first-child { text-align: left; }
pre { background: #f4f4f4; padding: 0.8em; overflow-x: auto; font-size: 0.85em; }
figure { margin: 1em 0; } figure img { max-width: 100%; border: 1px solid #ddd; }
figcaption { font-size: 0.85em; color: #555; }
summary { cursor: pointer; margin: 0.3em 0; }
"""
# Lists the images the browser could not decode in <body data-broken-images="...">.
_SCRIPT = """
window.addEventListener("load", function () {
  var broken = [];
  document.querySelectorAll("img").forEach(function (img) {
    if (!img.complete || img.naturalWidth === 0) { broken.push(img.alt); }
  });
  document.body.setAttribute("data-broken-images", broken.join(";"));
  document.body.setAttribute("data-images", String(document.images.length));
});
"""


def _num(value, fmt: str) -> str:
    return "–" if value is None else format(value, fmt)


def _table(header: list[str], rows: list[list[str]]) -> str:
    head = "".join(f"<th>{html.escape(h)}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(str(c))}</td>" for c in row) + "</tr>"
                   for row in rows)
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def _image(path: Path, alt: str) -> str:
    mime = {"png": "image/png", "gif": "image/gif"}[path.suffix.lstrip(".").lower()]
    data = base64.b64encode(path.read_bytes()).decode("ascii")
    return (f'<figure><img alt="{html.escape(alt)}" src="data:{mime};base64,{data}">'
            f"<figcaption>{html.escape(alt)}</figcaption></figure>")


def observer_summary(metrics: dict) -> str:
    """HTML table of one row per observer: its mean RMSE, max nRMSE and delay over the joints
    and its wrench RMSE per axis (with ground truth), or its RMS per joint (without)."""
    observers = metrics.get("observers", {})
    if not metrics.get("ground_truth"):
        return "<p>No ground truth in the recording: statistics of each estimate below.</p>"
    rows = []
    for prefix, obs in observers.items():
        if "error" in obs:
            rows.append([prefix, str(obs["error"])] + [""] * 8)
            continue
        wrench = obs.get("wrench_rmse") or {}
        rows.append([prefix, _num(obs.get("mean_rmse"), ".4f"), _num(obs.get("max_nrmse"), ".3f"),
                     _num(obs.get("max_delay_ms"), ".1f")]
                    + [_num(wrench.get(a), ".3f") for a in WRENCH_AXES])
    return _table(["observer", "mean RMSE [Nm]", "max nRMSE", "max delay [ms]"]
                  + [f"{a} RMSE [{'N' if a.startswith('f') else 'Nm'}]" for a in WRENCH_AXES],
                  rows)


def observer_tables(metrics: dict) -> str:
    """HTML tables per joint of every observer of an :func:`.report.analyze_bag` result, each
    in a ``<details>`` block."""
    parts = []
    truth = metrics.get("ground_truth")
    for prefix, obs in metrics.get("observers", {}).items():
        if "error" in obs:
            continue
        if truth:
            rows = [[name, _num(m["rmse"], ".4f"), _num(m["nrmse"], ".3f"),
                     _num(m["delay_ms"], ".1f"), _num(m["peak"], ".3f")]
                    for name, m in obs["joints"].items()]
            table = _table(["joint", "RMSE [Nm]", "nRMSE", "delay [ms]", "peak [Nm]"], rows)
        else:
            rows = [[name, _num(m["rms"], ".4f"), _num(m["mean"], ".4f"), _num(m["peak"], ".3f")]
                    for name, m in obs["joints"].items()]
            table = _table(["joint", "RMS [Nm]", "mean [Nm]", "peak [Nm]"], rows)
        parts.append(f"<details><summary>{html.escape(prefix)}</summary>{table}</details>")
    return "\n".join(parts)


def holds_table(metrics: dict) -> str:
    """HTML table of the compliance during the operator's holds (expected F/K against actual)."""
    holds = metrics.get("holds", [])
    stiffness = ", ".join(f"{k:g}" for k in metrics.get("stiffness", []))
    text = (f"<p>{len(holds)} holds; stiffness [{html.escape(stiffness)}] "
            f"({html.escape(str(metrics.get('stiffness_source', '')))}).</p>")
    if not holds:
        return text
    rows = []
    for h in holds:
        unit = "mrad" if h["kind"] == "twist" else "mm"
        exp = None if h["expected_along"] is None else h["expected_along"] * 1e3
        act = None if h["actual_along"] is None else h["actual_along"] * 1e3
        rows.append([h["index"], h["kind"], f"{h['t_start']:.2f}", f"{h['t_end']:.2f}",
                     f"{_num(exp, '.3f')} {unit}", f"{_num(act, '.3f')} {unit}",
                     _num(h["ratio"], ".3f"), _num(h["error_pct"], "+.1f")])
    return text + _table(["#", "kind", "start [s]", "end [s]", "expected (F/K)", "actual",
                          "ratio", "error [%]"], rows)


def _flat(prefix: str, value) -> list[list[str]]:
    if isinstance(value, dict):
        return [row for k, v in value.items() for row in _flat(f"{prefix}{k}.", v)]
    if isinstance(value, float):
        return [[prefix[:-1], f"{value:.6g}"]]
    if isinstance(value, list) and len(value) > 12:
        return [[prefix[:-1], f"[{len(value)} values]"]]
    return [[prefix[:-1], json.dumps(value)]]


def bag_config_text(bag) -> str | None:
    """The run configuration (YAML) stored in a bag's metadata record, or None."""
    from mcap.reader import make_reader

    from ..formats.bag import CONFIG_KEY, CONFIG_RECORD, mcap_files

    for path in mcap_files(bag):
        with open(path, "rb") as f:
            for record in make_reader(f).iter_metadata():
                if record.name == CONFIG_RECORD and CONFIG_KEY in record.metadata:
                    return record.metadata[CONFIG_KEY]
    return None


def write_report_html(out_dir: str | Path, metrics: dict, *, title: str, command: list[str],
                      config_text: str | None = None, animation: str | Path | None = None
                      ) -> Path:
    """Write ``out_dir/report.html`` (see the module docstring) and return its path.

    Args:
        out_dir: the folder holding the figures of :data:`.report.FIGURES` (those present are
            embedded).
        metrics: an :func:`.report.analyze_bag` result (with ``run`` and ``interaction`` when an
            experiment adds them).
        title: the page's title.
        command: the command line that reproduces the run (argument list).
        config_text: the run's configuration (YAML), or None.
        animation: the rendered GIF, or None.
    """
    out = Path(out_dir)
    sections = [f"<h1>{html.escape(title)}</h1>",
                "<h2>Reproduce</h2>", f"<pre>{html.escape(shlex.join(command))}</pre>",
                "<h2>Recording</h2>",
                _table(["duration [s]", "samples", "ground truth"],
                       [[_num(metrics.get("duration_s"), ".2f"), str(metrics.get("samples")),
                         "yes" if metrics.get("ground_truth") else "no"]]),
                "<h2>Observers</h2>", observer_summary(metrics),
                "<h2>Compliance during the holds</h2>", holds_table(metrics)]
    if animation is not None and Path(animation).is_file():
        sections += ["<h2>Animation</h2>", _image(Path(animation), Path(animation).name)]
    figures = [out / name for name in FIGURES if (out / name).is_file()]
    if figures:
        sections.append("<h2>Figures</h2>")
        sections += [_image(path, path.name) for path in figures]
    sections += ["<h2>Each joint</h2>", observer_tables(metrics)]
    for key, heading in (("interaction", "Contact"), ("run", "Run")):
        if key in metrics:
            sections += [f"<h2>{heading}</h2>", _table(["", "value"], _flat("", metrics[key]))]
    for note in metrics.get("notes", []):
        sections.append(f"<p>note: {html.escape(str(note))}</p>")
    if config_text:
        sections += ["<h2>Configuration</h2>", f"<pre>{html.escape(config_text)}</pre>"]
    page = (f'<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
            f"<title>{html.escape(title)}</title><style>{_STYLE}</style>"
            f"<script>{_SCRIPT}</script></head>\n<body>\n" + "\n".join(sections)
            + "\n</body></html>\n")
    path = out / REPORT_NAME
    out.mkdir(parents=True, exist_ok=True)
    path.write_text(page, encoding="utf-8")
    return path
