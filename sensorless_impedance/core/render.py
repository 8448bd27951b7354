"""Seeing the simulated robot: offscreen frames of a run, and MuJoCo's passive viewer.

Offscreen rendering needs an OpenGL context without a window: EGL (Mesa's software rasteriser
works without a GPU: Debian packages libegl1 and libegl-mesa0, with libgl1-mesa-dri) or OSMesa
(libosmesa6). :func:`gl_context` tries EGL, then OSMesa, then GLFW when a display exists, with
MuJoCo's own context classes, whatever ``MUJOCO_GL`` says, and names every failure when none
works. Frames are replayed from a run's true joint positions after the loop (rendering costs
nothing in the 1 kHz loop) and written as PNG files plus an animated GIF (Pillow, which
matplotlib brings).

:func:`open_viewer` opens MuJoCo's passive viewer on a plant when a display exists (a person can
push the robot with Ctrl + right drag; :meth:`.plant.PandaPlant.step` adds that perturbation to
the ground truth) and returns None with the reason when there is none, so a caller (the
``panda_sim`` node's ``viewer`` parameter) carries on headless.
"""

from __future__ import annotations

import os
from pathlib import Path

import mujoco
import numpy as np

#: Camera looking at the arm from the front-left, slightly above [m, deg].
CAMERA = {"lookat": (0.2, 0.0, 0.35), "distance": 1.25, "azimuth": 150.0, "elevation": -15.0}


class RenderUnavailable(RuntimeError):
    """No OpenGL context could be created; the message says what each backend answered."""


def display_available() -> bool:
    """True when an X11 or Wayland display is named in the environment."""
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def gl_context(width: int, height: int):
    """(context, backend name) of the first backend that works: egl, osmesa, then glfw (only
    with a display). Raises RenderUnavailable listing each backend's error."""
    errors = []
    backends = ["egl", "osmesa"] + (["glfw"] if display_available() else [])
    for name in backends:
        try:
            if name == "egl":
                from mujoco.egl import GLContext
            elif name == "osmesa":
                from mujoco.osmesa import GLContext
            else:
                from mujoco.glfw import GLContext
            ctx = GLContext(width, height)
            ctx.make_current()
            return ctx, name
        except Exception as e:  # each backend fails in its own way (ImportError, OSError, ...)
            errors.append(f"{name}: {type(e).__name__}: {e}")
    if not display_available():
        errors.append("glfw: not tried (no $DISPLAY or $WAYLAND_DISPLAY)")
    raise RenderUnavailable("no OpenGL context for offscreen rendering (" + "; ".join(errors)
                            + "). Install Mesa's EGL (apt-get install libegl1 libegl-mesa0 "
                              "libgl1-mesa-dri) or OSMesa (libosmesa6).")


class OffscreenRenderer:
    """Renders RGB frames (height, width, 3) uint8 of a MuJoCo model offscreen."""

    def __init__(self, model: mujoco.MjModel, width: int = 640, height: int = 480,
                 camera: dict | None = None):
        self.model = model
        self.width, self.height = int(width), int(height)
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, self.width)
        model.vis.global_.offheight = max(model.vis.global_.offheight, self.height)
        self.ctx, self.backend = gl_context(self.width, self.height)
        self.scene = mujoco.MjvScene(model, maxgeom=2000)
        self.option = mujoco.MjvOption()
        self.camera = mujoco.MjvCamera()
        for key, value in (camera or CAMERA).items():
            setattr(self.camera, key, value)
        self.context = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self.context)
        self.viewport = mujoco.MjrRect(0, 0, self.width, self.height)
        self._rgb = np.empty((self.height, self.width, 3), dtype=np.uint8)

    def render(self, data: mujoco.MjData) -> np.ndarray:
        mujoco.mjv_updateScene(self.model, data, self.option, None, self.camera,
                               mujoco.mjtCatBit.mjCAT_ALL, self.scene)
        mujoco.mjr_render(self.viewport, self.scene, self.context)
        mujoco.mjr_readPixels(self._rgb, None, self.viewport, self.context)
        return np.flipud(self._rgb).copy()

    def close(self) -> None:
        self.context.free()
        self.ctx.free()


def render_run(plant_config, stamp_ns: np.ndarray, q: np.ndarray, out_dir: str | Path, *,
               fps: float = 10.0, width: int = 480, height: int = 360,
               max_frames: int = 200) -> dict:
    """PNG frames and a GIF of a run's true joint positions ``q`` (N, 7) [rad].

    Args:
        plant_config: the run's PlantConfig (same model: surface, payload shown).
        stamp_ns: (N,) sample stamps [ns].
        out_dir: folder for ``frame_XXXX.png``, ``run.gif`` and ``strip.png`` (5 frames side
            by side) (created).
        fps: frames per simulated second; at most ``max_frames`` frames.

    Returns:
        ``{"frames": [paths], "gif": path | None, "backend": str | None, "message": str}``;
        without an OpenGL context nothing is written and ``message`` says why.
    """
    from PIL import Image

    from .plant import build_mujoco_model

    out = Path(out_dir)
    t = (np.asarray(stamp_ns) - stamp_ns[0]) * 1e-9
    n = min(max_frames, max(1, int(t[-1] * fps) + 1))
    times = np.linspace(0.0, t[-1], n)
    index = np.searchsorted(t, times).clip(0, len(t) - 1)
    model = build_mujoco_model(plant_config)
    model.geom_rgba[:] = (0.82, 0.83, 0.86, 1.0)  # collision meshes carry no colour
    from .plant import SURFACE_NAME

    sid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, SURFACE_NAME)
    if sid >= 0:
        model.geom_rgba[sid] = (0.55, 0.42, 0.3, 1.0)
    model.vis.headlight.ambient[:] = (0.35, 0.35, 0.35)
    data = mujoco.MjData(model)
    try:
        renderer = OffscreenRenderer(model, width, height)
    except RenderUnavailable as e:
        return {"frames": [], "gif": None, "backend": None, "message": f"render: {e}"}
    out.mkdir(parents=True, exist_ok=True)
    frames, images = [], []
    try:
        for k, i in enumerate(index):
            data.qpos[:] = q[i]
            mujoco.mj_forward(model, data)
            rgb = renderer.render(data)
            path = out / f"frame_{k:04d}.png"
            Image.fromarray(rgb).save(path)
            frames.append(str(path))
            images.append(Image.fromarray(rgb))
    finally:
        renderer.close()
    gif = out / "run.gif"
    images[0].save(gif, save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)
    strip = out / "strip.png"
    picks = [images[i] for i in np.linspace(0, len(images) - 1, min(5, len(images))).astype(int)]
    sheet = Image.new("RGB", (width * len(picks), height))
    for k, im in enumerate(picks):
        sheet.paste(im, (k * width, 0))
    sheet.save(strip)
    return {"frames": frames, "gif": str(gif), "strip": str(strip), "backend": renderer.backend,
            "message": f"render: {len(frames)} frames ({renderer.backend}), {gif} and {strip}"}


def open_viewer(plant, *, show_ui: bool = False):
    """MuJoCo's passive viewer on ``plant`` (a :class:`.plant.PandaPlant`), or None.

    Returns ``(handle, message)``: the handle (call ``handle.sync()`` after each plant step,
    ``handle.close()`` at the end; ``handle.is_running()`` tells whether the window is open) or
    None when there is no display or the viewer cannot start, and a message saying which.
    """
    if not display_available():
        return None, ("viewer: no display ($DISPLAY and $WAYLAND_DISPLAY unset): running "
                      "headless")
    try:
        import mujoco.viewer

        handle = mujoco.viewer.launch_passive(plant.model, plant.data, show_left_ui=show_ui,
                                              show_right_ui=show_ui)
    except Exception as e:  # no GL for GLFW, display refused, ...
        return None, (f"viewer: could not open MuJoCo's viewer ({type(e).__name__}: {e}): "
                      "running headless")
    return handle, "viewer: MuJoCo passive viewer open (Ctrl + right drag pushes the robot)"
