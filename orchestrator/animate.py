"""Animate a run folder: a video of the flight drawn from its ``log.csv`` and ``scenario.toml``.

``coopcl animate RUN_DIR`` writes ``RUN_DIR/animation.mp4`` (H.264 through the ffmpeg that the
``imageio-ffmpeg`` package ships; an animated GIF when no ffmpeg is found), headless: matplotlib
draws every frame off-screen, nothing needs a display.

What a frame shows, all in the world frame (z up), from the log row at or just before the frame's
time (rows are never interpolated; the time stamp is the row's):

- the payload, a box around its centre x_c (turned by its logged attitude when it has one), its
  recent path, and two arrows from x_c: the desired velocity v^d (black) and the payload's
  velocity xdot_c (red), both to the scale printed in the corner;
- the agents, each in its colour of the figures: a point at x_i, or a quadrotor drawn at its
  logged attitude (roll, pitch, yaw: R = Rz Ry Rx), its arms, its rotor discs and its body z axis;
- the contact springs, from the payload towards its attachment point x_c + r_i to the agent's
  attachment point, coloured by the force they carry, |f_i| (N); their length in the picture is
  drawn, not the millimetre deflection z_i, which no picture at this scale can show;
- an inset with the estimates' errors against the truth, relative, for the estimates the log
  has (drag C_hat_i, disturbance F_d_hat, mass M_hat_c), and a cursor at the frame's time;
- the camera follows the payload: the view is a cube centred on x_c.

Must not: run a simulation, or write anything but the one video file (written as ``NAME.part``
and renamed when complete, so a video that exists is whole).
"""
from __future__ import annotations

import math
import os
import shutil
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .animate_defaults import DEFAULTS
from .plots import ANGLES, COLUMNS, agent_color, column, has_columns
from .simulator import Interrupts

__all__ = ["Scene", "load_scene", "animate_run", "AnimationError", "ffmpeg_exe", "frame_rows", "rotation_zyx",
           "DEFAULTS"]

# DEFAULTS: the defaults of `coopcl animate` and animate_run (one place, animate_defaults.py: the CLI's help reads them).
# Bounds on what one command may ask for (docs/runs.md): beyond them it would run for hours or fill the memory.
MAX_FPS = 240  # frames per second of video
MAX_SIZE = (7680, 4320)  # pixels (8K UHD)
MAX_FRAMES = 100_000  # 67 minutes of video at 25 fps
MAX_GIF_BYTES = 1_000_000_000  # a GIF's frames are held in memory until it is written: frames x width x height
MIN_FRAMES_PER_SECOND = 10  # below this many frames per simulated second a warning says the motion will jump
TRAIL_S = 3.0  # seconds of the payload's path drawn behind it
BOX = np.array([0.35, 0.35, 0.25])  # the payload's drawn half extents, in units of the largest |r_i|


class AnimationError(Exception):
    """A run folder or an option that cannot be animated: the message is one line."""


# ---------------------------------------------------------------- the scene, from the log
@dataclass
class Scene:
    """A run's motion, one entry per log row (K rows, N agents); world frame, SI units."""

    name: str
    t: np.ndarray  # (K,) s
    x_c: np.ndarray  # (K, 3) payload centre, m
    R_c: np.ndarray | None  # (K, 3, 3) payload attitude (body to world), None: it does not turn
    x: np.ndarray  # (K, N, 3) agent positions (as measured), m
    R: np.ndarray | None  # (K, N, 3, 3) quadrotor attitudes, None: point agents
    v_d: np.ndarray  # (K, 3) desired velocity, m/s
    v_c: np.ndarray  # (K, 3) payload velocity, m/s
    f: np.ndarray  # (K, N, 3) contact forces f_i, N
    r: np.ndarray  # (N, 3) payload attachment points r_i in the payload frame, m
    d: np.ndarray  # (3,) the agents' attachment point in their body frame, m (quadrotors; 0 for points)
    arm: float | None  # quadrotor arm length, m; None: point agents
    errors: list[tuple[str, np.ndarray]]  # (label, (K,) relative error) of each estimate the log has
    cl_on: float | None  # time the CL terms switch on, s (None: not in the log, or never)

    @property
    def n(self) -> int:
        return self.x.shape[1]


def rotation_zyx(roll: np.ndarray, pitch: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotations R = Rz(yaw) Ry(pitch) Rx(roll) (body to world) of Z-Y-X Euler angles, rad."""
    cr, sr, cp, sp, cy, sy = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
    return np.stack([
        np.stack([cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr], axis=-1),
        np.stack([sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr], axis=-1),
        np.stack([-sp, cp * sr, cp * cr], axis=-1),
    ], axis=-2)


def load_scene(run_dir: str | Path) -> Scene:
    """The scene of a run folder (``log.csv`` and ``scenario.toml``); AnimationError if it has none."""
    from .logfile import LogError, read_log_frame
    from .scenario import ScenarioError, load_scenario
    from .summary import mass_truth, truth_vectors

    run = Path(run_dir)
    for f in ("log.csv", "scenario.toml"):
        if not (run / f).is_file():
            raise AnimationError(f"{run}: no {f} in this folder (is it a run folder?)")
    try:
        scn = load_scenario(run / "scenario.toml")
    except ScenarioError as exc:
        raise AnimationError(str(exc)) from None
    try:
        df = read_log_frame(run / "log.csv")
    except LogError as exc:
        raise AnimationError(str(exc)) from None
    n = len(scn["agents"])
    header = list(df.columns)
    for key in ("time", "payload_pos", "agent_pos", "v_d", "payload_vel", "contact_force"):
        if not has_columns(header, key, n):
            raise AnimationError(f"{run / 'log.csv'}: missing the columns {COLUMNS[key]} of {n} agents")
    if len(df) < 2:
        raise AnimationError(f"{run / 'log.csv'}: {len(df)} rows: nothing to animate")

    def vec(key, i=None):
        return np.stack([df[column(key, i, c)].to_numpy(float) for c in "xyz"], axis=-1)

    def attitude(key, i=None):
        names = [column(key, i, a=a) for a in ANGLES]
        if not all(c in df.columns for c in names):
            return None
        return rotation_zyx(*(df[c].to_numpy(float) for c in names))

    t = df[column("time")].to_numpy(float)
    quad = scn["plant"]["vehicle"] == "quadrotor"
    R = [attitude("agent_attitude", i) for i in range(1, n + 1)]
    tv = truth_vectors(scn)
    dims = 2 if scn["dimension"] == 2 else 3
    errors = []
    if has_columns(header, "drag_hat", n, "xyz"[:dims]):
        for i in range(1, n + 1):
            C = tv["C"][i - 1, :dims]
            e = np.linalg.norm(C - vec("drag_hat", i)[:, :dims], axis=1)
            errors.append((f"$\\hat C_{i}$", e / max(np.linalg.norm(C), 1e-12)))
    if has_columns(header, "disturbance_hat", 1, "xyz"[:dims]):
        F_d = tv["F_d"][:dims]
        e = np.linalg.norm(F_d - vec("disturbance_hat")[:, :dims], axis=1)
        norm = np.linalg.norm(F_d)
        errors.append(("$\\hat F_d$" if norm > 0 else "$\\hat F_d$ [N]", e / norm if norm > 0 else e))
    if column("mass_hat") in df.columns:
        M = mass_truth(scn, t)
        errors.append(("$\\hat M_c$", np.abs(M - df[column("mass_hat")].to_numpy(float)) / M))
    cl_on = None
    if column("learning_on") in df.columns:
        on = np.flatnonzero(df[column("learning_on")].to_numpy(float) > 0.5)
        cl_on = float(t[on[0]]) if len(on) else None
    return Scene(
        name=scn["name"], t=t, x_c=vec("payload_pos"), R_c=attitude("payload_attitude"),
        x=np.stack([vec("agent_pos", i) for i in range(1, n + 1)], axis=1),
        R=np.stack(R, axis=1) if quad and all(r is not None for r in R) else None,
        v_d=vec("v_d"), v_c=vec("payload_vel"),
        f=np.stack([vec("contact_force", i) for i in range(1, n + 1)], axis=1),
        r=np.array([a["attach"] for a in scn["agents"]], dtype=float),
        d=np.array(scn["quadrotor"]["attach_offset"], dtype=float) if quad else np.zeros(3),
        arm=float(scn["quadrotor"]["arm_length"]) if quad else None,
        errors=errors, cl_on=cl_on)


def frame_rows(t: np.ndarray, fps: float, speed: float, start: float, duration: float | None) -> np.ndarray:
    """Log row shown in each frame: frame k is at time start + k speed / fps (k from 0 while it is at
    most start + duration, or the log's end), and shows the last row logged at or before that time."""
    end = t[-1] if duration is None else min(t[-1], start + duration)
    step = speed / fps  # simulated seconds per frame
    count = int(math.floor((end - start) / step * (1 + 1e-12) + 1e-9)) + 1
    times = start + step * np.arange(count)
    return np.clip(np.searchsorted(t, times + 1e-9 * max(1.0, abs(end)), side="right") - 1, 0, len(t) - 1)


# ---------------------------------------------------------------- drawing
def _nice(x: float) -> float:
    """The largest of 1, 2, 5 times a power of ten at most x."""
    p = 10.0 ** math.floor(math.log10(x))
    return max(m * p for m in (1.0, 2.0, 5.0) if m * p <= x * (1 + 1e-12))


def _circle(radius: float, k: int = 14) -> np.ndarray:
    a = np.linspace(0.0, 2 * np.pi, k + 1)
    return np.stack([radius * np.cos(a), radius * np.sin(a), np.zeros_like(a)], axis=1)


_NAN = np.full((1, 3), np.nan)


def _joined(parts: list[np.ndarray]) -> np.ndarray:
    """Polylines as one (M, 3) array with NaN rows between them: one artist draws them all."""
    out = []
    for p in parts:
        out += [p, _NAN]
    return np.concatenate(out[:-1])


def _arrow(origin: np.ndarray, vec: np.ndarray) -> np.ndarray:
    """Shaft and a two-stroke head of an arrow from origin along vec (NaN if vec is tiny)."""
    length = float(np.linalg.norm(vec))
    if length < 1e-9:
        return np.full((2, 3), np.nan)
    u = vec / length
    side = np.cross(u, [0.0, 0.0, 1.0])
    if np.linalg.norm(side) < 1e-6:
        side = np.cross(u, [1.0, 0.0, 0.0])
    side /= np.linalg.norm(side)
    tip = origin + vec
    h = min(0.25 * length, 0.06 * length + 0.02)
    head = np.stack([tip - h * u + 0.5 * h * side, tip, tip - h * u - 0.5 * h * side])
    return _joined([np.stack([origin, tip]), head])


def _spring(a: np.ndarray, b: np.ndarray, amplitude: float, coils: int = 6) -> np.ndarray:
    """A zigzag from a to b."""
    ab = b - a
    length = float(np.linalg.norm(ab))
    if length < 1e-9:
        return np.stack([a, b])
    u = ab / length
    side = np.cross(u, [0.0, 0.0, 1.0])
    if np.linalg.norm(side) < 1e-6:
        side = np.cross(u, [1.0, 0.0, 0.0])
    side /= np.linalg.norm(side)
    s = np.linspace(0.0, 1.0, 2 * coils + 3)
    wiggle = np.zeros_like(s)
    wiggle[2:-2] = amplitude * np.where(np.arange(2 * coils - 1) % 2 == 0, 1.0, -1.0)
    return a + s[:, None] * ab + wiggle[:, None] * side


_BOX_EDGES = [(0, 1), (1, 3), (3, 2), (2, 0), (4, 5), (5, 7), (7, 6), (6, 4), (0, 4), (1, 5), (2, 6), (3, 7)]
_BOX_FACES = [(0, 1, 3, 2), (4, 5, 7, 6), (0, 1, 5, 4), (2, 3, 7, 6), (0, 2, 6, 4), (1, 3, 7, 5)]


class _Renderer:
    """One matplotlib figure, drawn off-screen, whose artists are moved to each frame's row.

    The inset, the key and the figure's background are drawn once and restored for every frame
    (blitting); a frame draws only the 3-D view, the inset's cursor and the time stamp. The 3-D
    view has no tick labels (their layout cost most of a frame): a floor grid fixed in the world,
    at the bottom of the view, slides under the bodies as the camera follows the payload.
    """

    def __init__(self, scene: Scene, size: tuple[int, int], dpi: int = 100):
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
        from mpl_toolkits.mplot3d.art3d import Poly3DCollection

        import matplotlib

        self.s = s = scene
        w, h = size
        self.fig = fig = Figure(figsize=(w / dpi, h / dpi), dpi=dpi)
        self.canvas = FigureCanvasAgg(fig)
        main_width = 0.66 if s.errors else 1.0
        self.ax = ax = fig.add_axes([0.0, 0.0, main_width, 1.0], projection="3d")
        ax.view_init(elev=22, azim=-55)
        ax.set_box_aspect((1, 1, 1), zoom=1.25)
        ax.set_axis_off()
        # Drawn in the order added (floor, path, payload, springs, agents, arrows), not sorted by depth:
        # the payload box is translucent, and nothing behind it disappears.
        ax.computed_zorder = False
        ax.patch.set_visible(False)  # the blitted background (the key's text under it) shows through
        ax.set_animated(True)  # drawn per frame, kept out of the blitted background
        rho = float(np.max(np.linalg.norm(s.r, axis=1))) if s.n else 0.0
        rho = rho if rho > 1e-6 else 0.1
        reach = rho + (1.45 * s.arm if s.arm else 0.0) + float(np.linalg.norm(s.d))
        self.half = 1.25 * reach + 0.05  # half side of the view cube, m
        self.grid_step = _nice(self.half / 2.5)  # m between floor lines
        self.corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)],
                                dtype=float) * (BOX * rho)  # the payload's drawn box
        speeds = np.linalg.norm(np.concatenate([s.v_d, s.v_c]), axis=1)
        vmax = float(np.nanmax(speeds)) if np.isfinite(speeds).any() and np.nanmax(speeds) > 0 else 1.0
        self.arrow_scale = _nice(0.9 * self.half / vmax)  # m of arrow per m/s
        fmags = np.linalg.norm(s.f, axis=2)
        f_max = float(np.nanpercentile(fmags, 99.5)) if np.isfinite(fmags).any() else 1.0
        self.f_max = f_max if f_max > 0 else 1.0
        self.cmap = matplotlib.colormaps["plasma"]
        if s.arm:
            from coopcl.plant.flight import rotor_positions

            self.rotors = rotor_positions(s.arm)
            self.disc = _circle(0.45 * s.arm)

        line = lambda **kw: ax.plot([], [], [], **kw)[0]  # noqa: E731
        self.floor = line(color="0.75", lw=0.6)
        self.shadows = line(color="0.6", ls="none", marker="o", ms=3, alpha=0.7)
        self.trail = line(color="0.45", lw=0.9)
        self.faces = Poly3DCollection([], facecolor=(0.55, 0.45, 0.35, 0.45), edgecolor=(0.25, 0.2, 0.15, 1.0),
                                      linewidths=0.8)
        ax.add_collection3d(self.faces)
        self.springs = [line(lw=1.6) for _ in range(s.n)]
        self.agents = [line(color=agent_color(i, s.n), lw=1.4, marker=None if s.arm else "o", ms=8)
                       for i in range(1, s.n + 1)]
        self.body_z = [line(color=agent_color(i, s.n), lw=0.9) for i in range(1, s.n + 1)] if s.arm else []
        self.v_d_arrow = line(color="k", lw=3.0)
        self.v_c_arrow = line(color="C3", lw=1.3)
        fig.text(0.015, 0.975, s.name, fontsize=9, family="monospace", va="top")
        # The one text drawn per frame, kept short: rendering its glyphs is a third of a frame's cost.
        self.stamp = fig.text(0.015, 0.935, "", fontsize=9, family="monospace", va="top", animated=True)
        fig.text(0.015, 0.02, f"arrows from $x_c$: $v^d$ (black), $\\dot x_c$ (red); 1 m/s = {self.arrow_scale:g} m\n"
                 f"springs: colour = $|f_i|$, 0 to {self.f_max:.3g} N (plasma); floor grid {self.grid_step:g} m, "
                 f"under the view", fontsize=7, va="bottom")
        self.inset = self._inset(fig) if s.errors else None
        self.canvas.draw()
        self.background = self.canvas.copy_from_bbox(fig.bbox)

    def _inset(self, fig):
        s = self.s
        ax = fig.add_axes([0.72, 0.30, 0.26, 0.40])
        self.dots = []
        for label, e in s.errors:
            agent = label.startswith("$\\hat C_")
            color = agent_color(int(label[8:-1]), s.n) if agent else ("k" if "F_d" in label else "C3")
            ax.semilogy(s.t, np.maximum(e, 1e-6), lw=0.9, color=color, label=label)
            self.dots.append((ax.plot([], [], "o", ms=3.5, color=color, animated=True)[0], e))
        ax.set_ylim(bottom=1e-6)
        ax.set_xlim(s.t[0], s.t[-1])
        if s.cl_on is not None:
            ax.axvline(s.cl_on, color="0.5", ls=":", lw=0.8)
        self.cursor = ax.axvline(s.t[0], color="k", lw=0.8, animated=True)
        ax.set_title("estimate errors against the truth (relative)", fontsize=7)
        ax.set_xlabel("t [s]", fontsize=7, labelpad=1)
        ax.tick_params(labelsize=6)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=6, ncol=3, loc="lower left", bbox_to_anchor=(0.0, 1.1), frameon=False,
                  handlelength=1.2, columnspacing=0.8)
        return ax

    def _floor(self, x_c: np.ndarray) -> np.ndarray:
        """World-fixed grid lines under the view cube centred on x_c."""
        hw, g = self.half, self.grid_step
        z = x_c[2] - hw
        lines = []
        for j in (0, 1):
            lo, hi = x_c[j] - hw, x_c[j] + hw
            for v in np.arange(math.ceil(lo / g) * g, hi, g):
                a = np.array([x_c[0] - hw, x_c[1] - hw, z])
                b = np.array([x_c[0] + hw, x_c[1] + hw, z])
                a[j] = b[j] = v
                lines.append(np.stack([a, b]))
        return _joined(lines) if lines else np.full((1, 3), np.nan)

    def draw(self, k: int) -> np.ndarray:
        """The frame of log row k, as an (H, W, 4) uint8 RGBA array (the canvas's own buffer)."""
        s, ax = self.s, self.ax
        x_c = s.x_c[k]
        R_c = s.R_c[k] if s.R_c is not None else np.eye(3)
        hw = self.half
        ax.set_xlim(x_c[0] - hw, x_c[0] + hw)
        ax.set_ylim(x_c[1] - hw, x_c[1] + hw)
        ax.set_zlim(x_c[2] - hw, x_c[2] + hw)
        self.floor.set_data_3d(*self._floor(x_c).T)
        pts = x_c + self.corners @ R_c.T
        self.faces.set_verts([pts[list(f)] for f in _BOX_FACES])
        past = s.x_c[max(0, np.searchsorted(s.t, s.t[k] - TRAIL_S)):k + 1].copy()
        past[np.any(np.abs(past - x_c) > hw, axis=1)] = np.nan  # 3-D lines are not clipped to the view
        self.trail.set_data_3d(*past.T)
        shadow = np.concatenate([s.x[k], x_c[None, :]])
        shadow[:, 2] = x_c[2] - hw
        self.shadows.set_data_3d(*shadow.T)
        for i in range(s.n):
            xi = s.x[k, i]
            if s.arm:
                Ri = s.R[k, i]
                rot = xi + self.rotors @ Ri.T
                discs = [rot[j] + self.disc @ Ri.T for j in range(4)]
                shape = _joined([np.stack([rot[0], rot[2]]), np.stack([rot[1], rot[3]]), *discs])
                self.body_z[i].set_data_3d(*np.stack([xi, xi + 0.6 * s.arm * Ri[:, 2]]).T)
                attach = xi + Ri @ s.d
            else:
                shape = xi[None, :]
                attach = xi
            self.agents[i].set_data_3d(*shape.T)
            anchor = x_c + R_c @ (BOX[0] * s.r[i])  # where the drawn spring leaves the payload
            self.springs[i].set_data_3d(*_spring(anchor, attach, 0.03 * hw).T)
            self.springs[i].set_color(self.cmap(min(1.0, float(np.linalg.norm(s.f[k, i])) / self.f_max)))
        self.v_d_arrow.set_data_3d(*_arrow(x_c, self.arrow_scale * s.v_d[k]).T)
        self.v_c_arrow.set_data_3d(*_arrow(x_c, self.arrow_scale * s.v_c[k]).T)
        cl = "" if s.cl_on is None else ("   CL on" if s.t[k] >= s.cl_on else "   CL off")
        self.stamp.set_text(f"t = {s.t[k]:.2f} s{cl}")
        canvas, fig = self.canvas, self.fig
        canvas.restore_region(self.background)
        fig.draw_artist(ax)
        fig.draw_artist(self.stamp)
        if self.inset is not None:
            self.cursor.set_xdata([s.t[k], s.t[k]])
            self.inset.draw_artist(self.cursor)
            for dot, e in self.dots:
                dot.set_data([s.t[k]], [max(e[k], 1e-6)])
                self.inset.draw_artist(dot)
        return np.asarray(canvas.buffer_rgba())  # (H, W, 4), valid until the next draw


# ---------------------------------------------------------------- writing
def ffmpeg_exe() -> str | None:
    """The ffmpeg that imageio-ffmpeg provides (its own binary, or IMAGEIO_FFMPEG_EXE), or None."""
    try:
        import imageio_ffmpeg
    except ImportError:
        return None
    try:
        exe = imageio_ffmpeg.get_ffmpeg_exe()
    except RuntimeError:
        return None
    # IMAGEIO_FFMPEG_EXE is returned unchecked: a path to nothing is no ffmpeg
    return exe if (os.path.isfile(exe) and os.access(exe, os.X_OK)) or shutil.which(exe) else None


class _Mp4:
    def __init__(self, path: Path, size: tuple[int, int], fps: float):
        import imageio_ffmpeg

        self._gen = imageio_ffmpeg.write_frames(str(path), size, pix_fmt_in="rgba", fps=fps, codec="libx264",
                                                quality=7, macro_block_size=2, output_params=["-f", "mp4"],
                                                ffmpeg_log_level="error")
        self._gen.send(None)

    def add(self, frame: np.ndarray) -> None:
        self._gen.send(frame)

    def close(self) -> None:
        self._gen.close()  # ffmpeg finishes the file and exits

    def abort(self) -> None:
        try:
            self._gen.close()
        except Exception:  # pragma: no cover - the .part file is removed anyway
            pass


class _Gif:
    """Frames reduced to a 128-colour palette as they come (a GIF holds no more than 256)."""

    def __init__(self, path: Path, size: tuple[int, int], fps: float):
        self.path, self.fps, self.frames = path, fps, []

    def add(self, frame: np.ndarray) -> None:
        from PIL import Image

        rgb = Image.fromarray(frame).convert("RGB")
        self.frames.append(rgb.quantize(colors=128, method=Image.Quantize.FASTOCTREE))

    def close(self) -> None:
        first, *rest = self.frames
        first.save(self.path, format="GIF", save_all=True, append_images=rest, duration=round(1000 / self.fps),
                   loop=0, optimize=False)

    def abort(self) -> None:
        self.frames = []


@dataclass
class AnimationResult:
    path: Path
    frames: int
    seconds: float  # simulated seconds shown
    wall_s: float  # time to draw and encode
    format: str


def animate_run(run_dir: str | Path, out: str | Path | None = None, *, fps: int = DEFAULTS["fps"],
                speed: float = DEFAULTS["speed"], start: float = DEFAULTS["start"],
                duration: float | None = DEFAULTS["duration"], size: tuple[int, int] = DEFAULTS["size"],
                progress: bool = False) -> AnimationResult:
    """Write the video of a run folder and return where, how many frames, and the wall time.

    ``fps``: frames per second of video; ``speed``: simulated seconds per second of video;
    ``start``, ``duration``: the part of the run to show, s (default: all of it); ``size``:
    (width, height) in pixels, even. ``out``: a path ending in ``.mp4`` or ``.gif`` (default
    ``RUN_DIR/animation.mp4``, or ``.gif`` when no ffmpeg is found). Raises AnimationError.
    """
    run = Path(run_dir)
    if not (isinstance(fps, int) and 0 < fps <= MAX_FPS):
        raise AnimationError(f"--fps: must be a whole number from 1 to {MAX_FPS}, got {fps!r}")
    if not (speed > 0 and math.isfinite(speed)):
        raise AnimationError(f"--speed: must be > 0, got {speed!r}")
    if duration is not None and not (duration > 0 and math.isfinite(duration)):
        raise AnimationError(f"--duration: must be > 0, got {duration!r}")
    w, h = size
    if not (w >= 160 and h >= 120 and w % 2 == 0 and h % 2 == 0):
        raise AnimationError(f"--size: width and height must be even and at least 160x120, got {w}x{h}")
    if w > MAX_SIZE[0] or h > MAX_SIZE[1]:
        raise AnimationError(f"--size: at most {MAX_SIZE[0]}x{MAX_SIZE[1]} pixels, got {w}x{h}")
    ffmpeg = ffmpeg_exe()
    if out is None:
        out = run / ("animation.mp4" if ffmpeg else "animation.gif")
        if not ffmpeg:
            warnings.warn("no ffmpeg found (MP4 needs the 'video' extra: pip install 'coopcl[video]'): writing a GIF",
                          stacklevel=2)
    out = Path(out)
    fmt = out.suffix.lower().lstrip(".")
    if fmt not in ("mp4", "gif"):
        raise AnimationError(f"--out: {out}: the name must end in .mp4 or .gif")
    if fmt == "mp4" and not ffmpeg:
        raise AnimationError(f"--out: {out}: no ffmpeg for MP4 (the 'video' extra ships one: pip install "
                             f"'coopcl[video]'), or write a .gif")
    if not out.parent.is_dir():
        raise AnimationError(f"--out: {out}: no folder {out.parent}")
    scene = load_scene(run)
    if not (scene.t[0] <= start < scene.t[-1]):
        raise AnimationError(f"--start: {start:g} s is outside the log ({scene.t[0]:g} to {scene.t[-1]:g} s)")
    end = scene.t[-1] if duration is None else min(scene.t[-1], start + duration)
    frames = math.floor((end - start) * fps / speed) + 1  # frame_rows' count, without making its arrays
    if frames > MAX_FRAMES:
        raise AnimationError(f"--fps {fps} --speed {speed:g}: {frames} frames for {end - start:g} s of the run; at "
                             f"most {MAX_FRAMES} (raise --speed, lower --fps or shorten --duration)")
    if fmt == "gif" and frames * w * h > MAX_GIF_BYTES:
        raise AnimationError(f"--out {out}: a GIF of {frames} frames of {w}x{h} is held in memory until written, "
                             f"{frames * w * h / 1e9:.1f} GB; at most {MAX_GIF_BYTES / 1e9:g} GB (fewer frames, a "
                             f"smaller --size, or an .mp4)")
    rows = frame_rows(scene.t, fps, speed, start, duration)
    per_s = fps / speed
    log_rate = (len(scene.t) - 1) / (scene.t[-1] - scene.t[0])
    if per_s < MIN_FRAMES_PER_SECOND:
        warnings.warn(f"{per_s:g} frames per simulated second (--fps {fps} / --speed {speed:g}): the motion will jump",
                      stacklevel=2)
    elif per_s > log_rate * (1 + 1e-9):
        warnings.warn(f"{per_s:g} frames per simulated second but the log has {log_rate:g} rows per second: "
                      "frames repeat rows", stacklevel=2)

    wall0 = time.perf_counter()
    renderer = _Renderer(scene, (w, h))
    part = out.with_name(out.name + ".part")
    writer = (_Mp4 if fmt == "mp4" else _Gif)(part, (w, h), fps)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(rows), desc=f"animate {scene.name}", unit="frame", leave=False)
    closed = False
    stop = Interrupts()  # SIGINT, SIGTERM: between two frames, never inside matplotlib's drawing or the encoder
    try:
        with stop:
            for k in rows:
                stop.check()
                writer.add(renderer.draw(int(k)))
                if bar is not None:
                    bar.update(1)
            stop.check()
            writer.close()
            closed = True
            stop.check()
            os.replace(part, out)
    except KeyboardInterrupt:
        raise
    except Exception as exc:  # ffmpeg or the disk failed (or ffmpeg got the terminal's Ctrl-C too)
        if stop.requested():
            raise KeyboardInterrupt from None
        if not isinstance(exc, OSError):
            raise
        raise AnimationError(f"{out}: could not write the video: {str(exc).strip().splitlines()[0]}") from None
    finally:
        if not closed:
            writer.abort()
        if bar is not None:
            bar.close()
        part.unlink(missing_ok=True)  # an interrupted or failed video leaves nothing
    shown = float(scene.t[rows[-1]] - scene.t[rows[0]])
    return AnimationResult(path=out, frames=len(rows), seconds=shown, wall_s=time.perf_counter() - wall0, format=fmt)
