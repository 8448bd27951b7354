"""Seeing the simulated robot: offscreen frames of a run, and MuJoCo's passive viewer.

Offscreen rendering needs an OpenGL context without a window: EGL (Mesa's software rasteriser
works without a GPU: Debian packages libegl1 and libegl-mesa0, with libgl1-mesa-dri) or OSMesa
(libosmesa6). :func:`gl_context` tries EGL, then OSMesa, then GLFW when a display exists, with
MuJoCo's own context classes, whatever ``MUJOCO_GL`` says, and names every failure when none
works. Frames are replayed from a run's true joint positions after the loop (rendering costs
nothing in the 1 kHz loop) and written as PNG files plus an animated GIF (Pillow, which
matplotlib brings). Each frame shows what the run is about, drawn with MuJoCo's own scene
geometry (``mjv_initGeom`` / ``mjv_connector`` into ``scene.geoms``, text with ``mjr_overlay``):
a floor, the base frame's axes (x red, y green, z blue), the TCP's trace (magnified
:data:`TRACE_GAIN` times about its start), the applied force (red) and the estimated force
(blue) as arrows of :data:`.markers.FORCE_SCALE` N per m from the TCP, and a caption: time,
applied and estimated force, the TCP's displacement from its start against F/K.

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

from .markers import COLORS, FORCE_SCALE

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
    """Renders RGB frames (height, width, 3) uint8 of a MuJoCo model offscreen.

    :meth:`render` takes the scene geometry to add (:class:`SceneGeom`, drawn with MuJoCo's own
    ``mjv_initGeom`` / ``mjv_connector`` into ``scene.geoms``) and a caption (``mjr_overlay``);
    :meth:`project` gives the pixel of a world point in the last frame.
    """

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
        self.context = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_100)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self.context)
        self.viewport = mujoco.MjrRect(0, 0, self.width, self.height)
        self._rgb = np.empty((self.height, self.width, 3), dtype=np.uint8)

    def render(self, data: mujoco.MjData, geoms: list[SceneGeom] = (),
               caption: tuple[str, str] | None = None) -> np.ndarray:
        """One frame of ``data`` with ``geoms`` added and ``caption`` (labels, values; one line
        each) at the bottom left. Geoms beyond the scene's capacity are left out."""
        scene = self.scene
        mujoco.mjv_updateScene(self.model, data, self.option, None, self.camera,
                               mujoco.mjtCatBit.mjCAT_ALL, scene)
        for geom in geoms:
            if scene.ngeom >= scene.maxgeom:
                break
            geom.add_to(scene.geoms[scene.ngeom])
            scene.ngeom += 1
        mujoco.mjr_render(self.viewport, scene, self.context)
        if caption is not None:
            mujoco.mjr_overlay(mujoco.mjtFont.mjFONT_NORMAL, mujoco.mjtGridPos.mjGRID_BOTTOMLEFT,
                               self.viewport, caption[0], caption[1], self.context)
        mujoco.mjr_readPixels(self._rgb, None, self.viewport, self.context)
        return np.flipud(self._rgb).copy()

    def project(self, point) -> tuple[float, float]:
        """(column, row) [px] of the world point (3,) [m] in the last frame (row 0 at the top),
        from the scene's OpenGL camera (its frustum at the near plane)."""
        cams = self.scene.camera
        pos = (cams[0].pos + cams[1].pos) / 2.0
        forward, up = np.asarray(cams[0].forward), np.asarray(cams[0].up)
        right = np.cross(forward, up)
        v = np.asarray(point, dtype=float) - pos
        depth = float(v @ forward)
        near = cams[0].frustum_near
        x, y = float(v @ right) * near / depth, float(v @ up) * near / depth
        bottom, top = cams[0].frustum_bottom, cams[0].frustum_top
        half_width = cams[0].frustum_width or (top - bottom) / 2.0 * self.width / self.height
        center = cams[0].frustum_center
        column = (x - (center - half_width)) / (2.0 * half_width) * self.width
        row = (top - y) / (top - bottom) * self.height
        return column, row

    def close(self) -> None:
        self.context.free()
        self.ctx.free()


class SceneGeom:
    """One geom added to a frame: an arrow or line between two points, or a plane.

    Args:
        kind: ``mujoco.mjtGeom`` (mjGEOM_ARROW, mjGEOM_LINE, mjGEOM_CYLINDER: connectors from
            ``start`` to ``end``; mjGEOM_PLANE: ``start`` its centre, ``size`` its half sizes).
        rgba: colour.
        width: connector width [m] (mjGEOM_LINE: [px]).
    """

    def __init__(self, kind, start, end=None, rgba=(1.0, 1.0, 1.0, 1.0), width: float = 0.01,
                 size=(1.0, 1.0, 0.1), emission: float = 0.0):
        self.kind, self.width, self.emission = kind, float(width), float(emission)
        self.start = np.asarray(start, dtype=float)
        self.end = None if end is None else np.asarray(end, dtype=float)
        self.rgba = np.asarray(rgba, dtype=np.float32)
        self.size = np.asarray(size, dtype=float)

    def add_to(self, geom: mujoco.MjvGeom) -> None:
        mujoco.mjv_initGeom(geom, self.kind, self.size, self.start, np.eye(3).ravel(), self.rgba)
        if self.end is not None:
            mujoco.mjv_connector(geom, self.kind, self.width, self.start, self.end)
        geom.emission = self.emission
        geom.category = mujoco.mjtCatBit.mjCAT_DECOR


#: Colours of the rendered overlays (rgba): the same as the 3-D view's (core/markers.py).
APPLIED_RGBA = COLORS["true_wrench"]
ESTIMATED_RGBA = COLORS["ekf_observer"]
TRACE_RGBA = (1.0, 0.9, 0.0, 1.0)
FLOOR_RGBA = (0.32, 0.35, 0.4, 1.0)
#: The TCP trace is drawn magnified about the TCP's start position by this factor (the
#: millimetres of compliance would be a few pixels); the caption says so.
TRACE_GAIN = 10.0
#: The estimated force's arrow starts this far from the TCP along the base y axis [m], beside
#: the applied force's (which starts at the TCP), so that both show when they agree.
ESTIMATE_OFFSET = 0.04
#: Forces below this are not drawn (the caption gives their value) [N].
MIN_ARROW_FORCE = 1.0
_TRACE_PERIOD_S = 0.01  # spacing of the trace's points [s]
_MAX_TRACE = 1500  # most trace segments drawn in a frame
_ARROW_WIDTH = 0.012  # [m]
_AXIS_LENGTH = 0.3  # base frame axes [m]


def run_geoms(t: np.ndarray, p_tcp: np.ndarray, applied: np.ndarray | None,
              estimated: np.ndarray | None, i: int) -> list[SceneGeom]:
    """The geoms of the frame at sample ``i``: floor, base frame axes,
    the TCP trace up to it, the applied and estimated force arrows (:data:`.markers.FORCE_SCALE`
    N per m) from the TCP.

    Args:
        t: (N,) sample times [s]; p_tcp: (N, 3) TCP positions [m];
        applied, estimated: (N, 6) wrenches [N, Nm] the environment applies at the TCP (base
            frame), or None.
    """
    out = [SceneGeom(mujoco.mjtGeom.mjGEOM_PLANE, (0.3, 0.0, 0.0), rgba=FLOOR_RGBA,
                     size=(0.8, 0.8, 0.05))]
    for axis in range(3):
        rgba = np.zeros(4)
        rgba[axis], rgba[3] = 1.0, 1.0
        end = np.zeros(3)
        end[axis] = _AXIS_LENGTH
        out.append(SceneGeom(mujoco.mjtGeom.mjGEOM_CYLINDER, (0.0, 0.0, 0.002), end + [0, 0, 0.002],
                             rgba=rgba, width=0.006))
    step = max(1, int(round(_TRACE_PERIOD_S / max(np.median(np.diff(t)), 1e-9)))) \
        if len(t) > 1 else 1
    idx = np.arange(0, i + 1, step)
    if len(idx) > _MAX_TRACE:
        idx = idx[np.linspace(0, len(idx) - 1, _MAX_TRACE).astype(int)]
    trace = p_tcp[0] + TRACE_GAIN * (p_tcp[idx] - p_tcp[0])
    for a, b in zip(trace[:-1], trace[1:], strict=True):
        out.append(SceneGeom(mujoco.mjtGeom.mjGEOM_LINE, a, b, rgba=TRACE_RGBA, width=3.0))
    for wrench, rgba, offset in ((applied, APPLIED_RGBA, 0.0),
                                 (estimated, ESTIMATED_RGBA, ESTIMATE_OFFSET)):
        if wrench is None:
            continue
        f = wrench[i, :3]
        if np.linalg.norm(f) >= MIN_ARROW_FORCE:
            start = p_tcp[i] + (0.0, offset, 0.0)
            out.append(SceneGeom(mujoco.mjtGeom.mjGEOM_ARROW, start, start + f / FORCE_SCALE,
                                 rgba=rgba, width=_ARROW_WIDTH, emission=0.4))
    return out


def caption(t_frame: float, i: int, p_tcp: np.ndarray, applied: np.ndarray | None,
            estimated: np.ndarray | None, stiffness) -> tuple[str, str]:
    """(labels, values) of the frame's caption: time, applied and estimated force, the TCP's
    displacement from its start against F/K."""
    labels, values = ["t"], [f"{t_frame:.2f} s"]
    if applied is not None:
        labels.append("applied F (red)")
        values.append(_force_text(applied[i, :3]))
    if estimated is not None:
        labels.append("estimated F (blue)")
        values.append(_force_text(estimated[i, :3]))
    d = (p_tcp[i] - p_tcp[0]) * 1e3
    labels.append("displacement")
    values.append(f"{np.linalg.norm(d):.1f} mm ({d[0]:+.1f}, {d[1]:+.1f}, {d[2]:+.1f})")
    if applied is not None and stiffness is not None:
        fk = applied[i, :3] / np.asarray(stiffness, dtype=float)[:3] * 1e3
        labels.append("F/K")
        values.append(f"{np.linalg.norm(fk):.1f} mm ({fk[0]:+.1f}, {fk[1]:+.1f}, {fk[2]:+.1f})")
    labels.append("trace (yellow)")
    values.append(f"x{TRACE_GAIN:g}; arrows {FORCE_SCALE:g} N per m")
    return "\n".join(labels), "\n".join(values)


def _force_text(f) -> str:
    return f"{np.linalg.norm(f):.1f} N ({f[0]:+.1f}, {f[1]:+.1f}, {f[2]:+.1f})"


def render_run(plant_config, stamp_ns: np.ndarray, q: np.ndarray, out_dir: str | Path, *,
               applied: np.ndarray | None = None, estimated: np.ndarray | None = None,
               stiffness=None, fps: float = 10.0, width: int = 640, height: int = 480,
               max_frames: int = 200) -> dict:
    """PNG frames and a GIF of a run's true joint positions ``q`` (N, 7) [rad], with the floor,
    the base frame (x red, y green, z blue), the TCP's trace (:data:`TRACE_GAIN`), the applied
    and estimated force arrows (:data:`.markers.FORCE_SCALE` N per m) and a caption.

    Args:
        plant_config: the run's PlantConfig (same model: surface, payload shown).
        stamp_ns: (N,) sample stamps [ns].
        out_dir: folder for ``frame_XXXX.png``, ``run.gif`` and ``strip.png`` (5 frames side
            by side) (created).
        applied: (N, 6) the wrench the environment applies at the TCP [N, Nm] (base frame), or
            None; estimated: (N, 6) an observer's estimate of it, or None.
        stiffness: (3,) or (6,) the impedance stiffness [N/m, ...] for the caption's F/K.
        fps: frames per simulated second; at most ``max_frames`` frames.

    Returns:
        ``{"frames": [paths], "gif": path | None, "backend": str | None, "message": str,
        "strip": path, "times": [s], "tcp": [(3,) m], "tcp_pixels": [(column, row) px]}``
        (each frame's time, TCP and the TCP's pixel, :meth:`OffscreenRenderer.project`);
        without an OpenGL context nothing is written and ``message`` says why.
    """
    from PIL import Image

    from .conventions import TCP_FRAME
    from .plant import SURFACE_NAME, build_mujoco_model

    out = Path(out_dir)
    t = (np.asarray(stamp_ns) - stamp_ns[0]) * 1e-9
    n = min(max_frames, max(1, int(t[-1] * fps) + 1))
    times = np.linspace(0.0, t[-1], n)
    index = np.searchsorted(t, times).clip(0, len(t) - 1)
    model = build_mujoco_model(plant_config)
    model.geom_rgba[:] = (0.82, 0.83, 0.86, 1.0)  # collision meshes carry no colour
    sid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, SURFACE_NAME)
    if sid >= 0:
        model.geom_rgba[sid] = (0.55, 0.42, 0.3, 1.0)
    model.vis.headlight.ambient[:] = (0.35, 0.35, 0.35)
    data = mujoco.MjData(model)
    tcp_body = model.body(TCP_FRAME).id
    p_tcp = np.empty((len(t), 3))
    for k in range(len(t)):  # the TCP of every sample, for the trace
        data.qpos[:] = q[k]
        mujoco.mj_kinematics(model, data)
        p_tcp[k] = data.xpos[tcp_body]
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
            rgb = renderer.render(data, run_geoms(t, p_tcp, applied, estimated, i),
                                  caption(times[k], i, p_tcp, applied, estimated, stiffness))
            path = out / f"frame_{k:04d}.png"
            Image.fromarray(rgb).save(path)
            frames.append(str(path))
            images.append(Image.fromarray(rgb))
        projections = [renderer.project(p_tcp[i]) for i in index]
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
            "times": times.tolist(), "tcp": p_tcp[index].tolist(),
            "tcp_pixels": [list(p) for p in projections],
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
