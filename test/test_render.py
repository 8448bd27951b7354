"""Offscreen frames of a run and the viewer's behaviour without a display."""

from __future__ import annotations

import numpy as np
import pytest

from sensorless_impedance.core import render
from sensorless_impedance.core.conventions import Q_READY
from sensorless_impedance.core.params import make_config
from sensorless_impedance.core.plant import PandaPlant


def test_viewer_without_display_returns_none_and_says_so(monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    plant = PandaPlant(make_config("plant"))
    handle, message = render.open_viewer(plant)
    assert handle is None and "no display" in message and "headless" in message


def test_frames_of_a_run(tmp_path):
    try:
        render.gl_context(64, 48)[0].free()
    except render.RenderUnavailable as e:
        # What the user sees then: the reason, and nothing written.
        out = render.render_run(make_config("plant"), np.array([0, 10**9]),
                                np.tile(Q_READY, (2, 1)), tmp_path / "frames")
        assert out["frames"] == [] and "no OpenGL context" in out["message"]
        pytest.skip(f"no offscreen OpenGL here: {e}")
    from PIL import Image

    q = np.tile(Q_READY, (2001, 1))
    q[:, 0] = np.linspace(0.0, 0.8, 2001)  # joint 1 turns: frames differ
    out = render.render_run(make_config("plant", {"surface": True, "surface_height": 0.3}),
                            np.arange(2001) * 10**6, q, tmp_path / "frames", fps=2, width=96,
                            height=72)
    assert len(out["frames"]) == 5 and out["gif"].endswith("run.gif")
    first = np.asarray(Image.open(out["frames"][0]))
    last = np.asarray(Image.open(out["frames"][-1]))
    assert first.shape == (72, 96, 3) and first.std() > 5.0  # not a blank image
    assert np.abs(first.astype(int) - last.astype(int)).mean() > 1.0
    assert out["backend"] in ("egl", "osmesa", "glfw")
