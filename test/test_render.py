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


def _pixels_near(image: np.ndarray, pixel, radius: float, rgba) -> int:
    """Pixels within ``radius`` [px] of ``pixel`` (column, row) of the colour ``rgba`` (the
    overlay's colour, lit or in shadow: its dominant channel high, the others low)."""
    rows, cols = np.mgrid[:image.shape[0], :image.shape[1]]
    near = (cols - pixel[0]) ** 2 + (rows - pixel[1]) ** 2 <= radius ** 2
    rgb = image.astype(int)
    main = int(np.argmax(rgba[:3]))
    others = [c for c in range(3) if rgba[c] < 0.5]
    match = rgb[..., main] > 120
    for c in others:
        match &= rgb[..., c] < rgb[..., main] * 0.45
    return int((near & match).sum())


def test_rendered_arrows_appear_at_the_tcp_during_a_push_and_not_before(tmp_path):
    """The applied (red) and estimated (blue) force arrows are drawn from the projected TCP
    while the push lasts; before it (same pose, same camera) there are none there."""
    try:
        render.gl_context(64, 48)[0].free()
    except render.RenderUnavailable as e:
        pytest.skip(f"no offscreen OpenGL here: {e}")
    from PIL import Image

    n = 2001
    q = np.tile(Q_READY, (n, 1))
    applied = np.zeros((n, 6))
    applied[1000:, 2] = -20.0  # 20 N down from 1 s [N]
    out = render.render_run(make_config("plant"), np.arange(n) * 10**6, q, tmp_path / "frames",
                            applied=applied, estimated=0.9 * applied,
                            stiffness=(2000.0, 2000.0, 2000.0), fps=2, width=320, height=240)
    times = np.array(out["times"])
    assert times[0] < 1.0 < times[-1]
    for k, t in enumerate(times):
        image = np.asarray(Image.open(out["frames"][k]))
        tcp = out["tcp_pixels"][k]
        assert 0 <= tcp[0] < 320 and 0 <= tcp[1] < 240  # the TCP is in view
        red = _pixels_near(image, tcp, 25.0, render.APPLIED_RGBA)
        blue = _pixels_near(image, tcp, 25.0, render.ESTIMATED_RGBA)
        if t < 1.0:
            assert red == 0 and blue == 0, (t, red, blue)
        else:
            assert red > 10 and blue > 10, (t, red, blue)
    # The floor: the bottom of the frame is not the black background.
    assert np.asarray(Image.open(out["frames"][0]))[-20:, 80:240].mean() > 20.0
