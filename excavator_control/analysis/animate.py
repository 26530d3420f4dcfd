"""``excavator animate BAG…``: the arm at work, one panel per bag, from the recorded states,
configuration and soil force, as a GIF (one palette for every frame) or an MP4 (ffmpeg);
docs/ANALYSIS.md, "The animation".
"""
from __future__ import annotations

import argparse
import math
import sys
import time
from dataclasses import dataclass
from io import BytesIO
from pathlib import Path
from typing import Sequence

import numpy as np
from matplotlib import animation
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Rectangle
from PIL import Image

from ..core.kinematics import joint_positions
from ..core.soil import SoilLoad
from .coverage import run_time
from .figures import run_name
from .metrics import tip_error, tip_positions
from .reader import BagError, Run

FPS = 10.0
HOLD_S = 1.0
DPI = 80
#: colours of the GIF's palette (one for every frame)
PALETTE_COLOURS = 64
PANEL_WIDTH = 4.2               # inches per panel (336 px at DPI); the height follows the arm
#: longest soil force arrow [m], drawn for the largest |F| of all runs
ARROW_M = 2.0
#: the zoom strip: half its width [m] around the desired tip K(θd)
ZOOM_HALF_M = 0.5
#: height of the zoom strip / the panel's width
ZOOM_STRIP = 0.3
_ARM = '#d08c00'
_BUCKET = '#555555'
_TRACE = '#1f6fb4'
_FORCE = '#c0262d'
_SOIL = '#ece3da'


@dataclass
class _Panel:
    """What one run contributes to the animation, precomputed for every state."""

    run: Run
    t: np.ndarray                  # run time [s]
    points: np.ndarray             # (n, 5, 2): O1, O2, O3, O4, K
    desired: np.ndarray            # (n, 2): the desired tip K(θd)
    ok: np.ndarray                 # (n,) finite joint angles
    tip_err_mm: np.ndarray         # (n,)
    force: np.ndarray | None       # (n, 2) soil force on the tip [N] (x, z), NaN unknown
    force_kn: np.ndarray | None    # (n,) F [kN]


def _panel(run: Run) -> _Panel:
    if not run.has_config:
        raise BagError(f'{run.path}: the animation needs the machine\'s geometry: no '
                       'configuration recorded (controller/config, run/config); give it with '
                       '--config FILE')
    m = run.cfg.machine
    q = np.asarray(run.q, dtype=float)
    ok = np.all(np.isfinite(q), axis=1)
    qs = np.where(ok[:, None], q, 0.0)          # only finite angles reach the kinematics
    pts = joint_positions(m, qs.T, xp=np)
    n = len(q)
    points = np.stack([np.stack([np.broadcast_to(np.asarray(c, dtype=float), (n,)) for c in xz],
                                axis=1) for xz in [(0.0, 0.0), *pts]], axis=1)
    points[~ok] = np.nan
    err = tip_error(run) * 1000.0
    force = force_kn = None
    if run.soil is not None:
        s = np.asarray(run.soil, dtype=float)
        good = np.all(np.isfinite(s), axis=1)
        fx, fz = SoilLoad(m, run.cfg.soil, run.cfg.planner).tip_force_of(s[:, 1], s[:, 2])
        force = np.where(good[:, None], np.stack([fx, fz], axis=1), np.nan)
        force_kn = np.where(good, s[:, 0] / 1000.0, np.nan)
    desired = np.asarray(tip_positions(run)[1], dtype=float)
    return _Panel(run, run_time(run), points, desired, ok, err, force, force_kn)


def frame_times(runs: Sequence[Run], step: float) -> np.ndarray:
    """Run times of the frames: 0, step, 2 step, … up to the end of the longest run."""
    if not (math.isfinite(step) and step > 0):
        raise ValueError(f'frame step must be a positive number of seconds, got {step}')
    end = max(float(run_time(r)[-1]) for r in runs)
    n = int(math.floor(max(end, 0.0) / step + 1e-9)) + 1
    return np.arange(n) * step


def _limits(panels: Sequence[_Panel]) -> tuple[tuple[float, float], tuple[float, float]]:
    """The x and z ranges of every panel: the arm's points and the task lines."""
    tasks = [p.run.cfg.planner for p in panels]
    x = np.concatenate([p.points[p.ok, :, 0].ravel() for p in panels]
                       + [np.array([t.start_x, t.end_x]) for t in tasks])
    z = np.concatenate([p.points[p.ok, :, 1].ravel() for p in panels]
                       + [np.array([t.start_z, t.end_z]) for t in tasks])
    pad = 0.08 * max(np.ptp(x), np.ptp(z), 1.0)
    xlim = (float(x.min() - 2.2), float(x.max() + pad))      # room for the machine's body
    return xlim, (float(z.min() - pad - 0.4), float(z.max() + pad))


class _Artists:
    """The artists of one panel (the arm, and below it a strip zoomed on the tip), updated
    frame by frame."""

    def __init__(self, ax, zoom, panel: _Panel, xlim, zlim, arrow_scale: float) -> None:
        self.p = panel
        run = panel.run
        task = run.cfg.planner
        ax.set_xlim(*xlim)
        ax.set_ylim(*zlim)
        ax.set_aspect('equal')
        line = ([task.start_x, task.end_x], [task.start_z, task.end_z])
        gx = np.array([xlim[0] - 50.0, xlim[1] + 50.0])      # the task surface through it
        gz = task.start_z + task.slope * (gx - task.start_x)
        for a in (ax, zoom):
            a.set_xticks([])
            a.set_yticks([])
            for sp in a.spines.values():
                sp.set_color('0.7')
            a.fill_between(gx, gz, gz - 100.0, color=_SOIL, lw=0)
        ax.plot(*line, '--', color='k', lw=1.0, label='task line')
        zoom.plot(*line, color='k', lw=0.8)
        ax.add_patch(Rectangle((-2.0, -0.9), 2.1, 1.1, color='0.35', lw=0, zorder=1))  # body
        self.trace, = ax.plot([], [], color=_TRACE, lw=1.5, label='tip trace')
        self.arm, = ax.plot([], [], color=_ARM, lw=4, solid_capstyle='round')
        self.bucket, = ax.plot([], [], color=_BUCKET, lw=3.5, solid_capstyle='round')
        self.pins, = ax.plot([], [], 'o', ms=3.5, mfc='w', mec='k', mew=0.8)
        self.arrow = None
        if panel.force is not None:
            self.arrow = ax.quiver([0.0], [0.0], [0.0], [0.0], angles='xy', scale_units='xy',
                                   scale=1.0 / arrow_scale, color=_FORCE, width=0.012,
                                   headwidth=3.5, headlength=4, headaxislength=3.5, zorder=5)
        ax.set_title(run_name(run), fontsize=9)
        self.text = ax.text(0.02, 0.97, '', transform=ax.transAxes, va='top', ha='left',
                            fontsize=7.5, family='monospace')
        # the strip: 2 ZOOM_HALF_M wide, centred on the desired tip (its height: set_zoom)
        self.z_trace, = zoom.plot([], [], color=_TRACE, lw=1.2)
        self.z_bucket, = zoom.plot([], [], color=_BUCKET, lw=3, solid_capstyle='butt')
        self.z_tip, = zoom.plot([], [], 'o', ms=4, color=_TRACE, label='tip K(θ) (zoom)')
        self.z_ref, = zoom.plot([], [], '+', ms=9, mew=1.5, color='k',
                                label='desired K(θd) (zoom)')
        zoom.text(0.01, 0.95, f'zoom at the tip, {2 * ZOOM_HALF_M:g} m wide',
                  transform=zoom.transAxes, va='top', ha='left', fontsize=6.5, color='0.3')
        self.z_note = zoom.text(0.99, 0.95, '', transform=zoom.transAxes, va='top', ha='right',
                                fontsize=6.5, color=_TRACE)
        ax.legend(handles=[*ax.get_lines()[:2], self.z_tip, self.z_ref], loc='lower left',
                  fontsize=6, frameon=False, ncol=2, handlelength=1.5, columnspacing=1.0)
        self.zoom = zoom
        self.z_half = ZOOM_HALF_M * ZOOM_STRIP
        self.trace_x = panel.points[:, 4, 0]
        self.trace_z = panel.points[:, 4, 1]

    def set_zoom_aspect(self) -> None:
        """After the layout: the strip's height in m so that it is to scale."""
        box = self.zoom.get_window_extent()
        self.z_half = ZOOM_HALF_M * box.height / box.width

    def update(self, t_run: float) -> None:
        p = self.p
        i = max(0, int(np.searchsorted(p.t, t_run + 1e-9, side='right')) - 1)
        ok = np.flatnonzero(p.ok[:i + 1])
        if not len(ok):
            self.text.set_text(f't = {t_run:4.1f} s\nno valid state yet')
            return
        k = int(ok[-1])                  # the last state with finite angles
        pts = p.points[k]
        self.arm.set_data(pts[:4, 0], pts[:4, 1])
        self.bucket.set_data(pts[3:, 0], pts[3:, 1])
        self.pins.set_data(pts[1:4, 0], pts[1:4, 1])
        self.trace.set_data(self.trace_x[:k + 1], self.trace_z[:k + 1])
        self.z_trace.set_data(self.trace_x[:k + 1], self.trace_z[:k + 1])
        self.z_bucket.set_data(pts[3:, 0], pts[3:, 1])
        self.z_tip.set_data([pts[4, 0]], [pts[4, 1]])
        centre = p.desired[k] if np.all(np.isfinite(p.desired[k])) else pts[4]
        self.z_ref.set_data([centre[0]], [centre[1]])
        self.zoom.set_xlim(centre[0] - ZOOM_HALF_M, centre[0] + ZOOM_HALF_M)
        self.zoom.set_ylim(centre[1] - self.z_half, centre[1] + self.z_half)
        off = (abs(pts[4, 0] - centre[0]) > ZOOM_HALF_M
               or abs(pts[4, 1] - centre[1]) > self.z_half)
        self.z_note.set_text(f'tip outside the strip ({p.tip_err_mm[k] / 10:.0f} cm away)'
                             if off else '')
        lines = [f't = {t_run:4.1f} s', f'tip error {p.tip_err_mm[k]:5.1f} mm']
        if self.arrow is not None:
            f = p.force[k]
            if np.all(np.isfinite(f)):
                self.arrow.set_offsets([pts[4]])
                self.arrow.set_UVC([f[0]], [f[1]])
                self.arrow.set_visible(True)
                lines.append(f'soil F {p.force_kn[k]:5.1f} kN')
            else:
                self.arrow.set_visible(False)
                lines.append('soil F unknown')
        else:
            lines.append('soil force not recorded')
        if t_run > p.t[-1] + 1e-9:
            lines.append(f'(run ended at {p.t[-1]:.2f} s)')
        self.text.set_text('\n'.join(lines))


def _figure(n: int, xlim, zlim) -> tuple[Figure, list, list]:
    """Panels in rows of up to 3; each the arm over a zoom strip."""
    cols = min(n, 3)
    rows = int(math.ceil(n / cols))
    main_h = PANEL_WIDTH * (zlim[1] - zlim[0]) / (xlim[1] - xlim[0])
    strip_h = ZOOM_STRIP * PANEL_WIDTH
    fig = Figure(figsize=(PANEL_WIDTH * cols, (main_h + strip_h + 0.35) * rows),
                 layout='constrained')
    FigureCanvasAgg(fig)
    grid = fig.add_gridspec(2 * rows, cols, height_ratios=[main_h, strip_h] * rows)
    axes, zooms = [], []
    for k in range(n):
        r, c = divmod(k, cols)
        axes.append(fig.add_subplot(grid[2 * r, c]))
        zooms.append(fig.add_subplot(grid[2 * r + 1, c]))
    return fig, axes, zooms


def animate(runs: Sequence[Run], out: Path | str, *, fps: float = FPS,
            step: float | None = None, hold: float = HOLD_S, dpi: int = DPI,
            mp4: bool = False) -> list[Path]:
    """Write the animation of ``runs`` side by side to ``out`` (``.gif``, or ``.mp4``);
    with ``mp4`` also ``out`` with suffix ``.mp4`` when ffmpeg is available. Returns the
    files written."""
    if not runs:
        raise ValueError('animate: no runs')
    if not (math.isfinite(fps) and 0 < fps <= 100):
        raise ValueError(f'--fps must be in (0, 100], got {fps}')
    if not (math.isfinite(hold) and 0 <= hold <= 60):
        raise ValueError(f'--hold must be in [0, 60] s, got {hold}')
    if not 20 <= dpi <= 300:
        raise ValueError(f'--dpi must be in [20, 300], got {dpi}')
    out = Path(out)
    if out.suffix.lower() not in ('.gif', '.mp4'):
        raise ValueError(f'{out}: the animation is written as .gif or .mp4')
    step = 1.0 / fps if step is None else float(step)
    times = frame_times(runs, step)
    panels = [_panel(r) for r in runs]
    xlim, zlim = _limits(panels)
    forces = [p for p in panels if p.force_kn is not None and np.isfinite(p.force_kn).any()]
    fmax = max((float(np.nanmax(np.abs(p.force_kn))) for p in forces), default=0.0)
    arrow_scale = ARROW_M / (1000.0 * fmax) if fmax > 0 else 0.0     # m per N
    fig, axes, zooms = _figure(len(panels), xlim, zlim)
    fig.set_dpi(dpi)
    artists = [_Artists(ax, zoom, p, xlim, zlim, arrow_scale)
               for ax, zoom, p in zip(axes, zooms, panels)]
    for a in artists:
        a.update(float(times[-1]))
    fig.canvas.draw()                  # lay the figure out once, then keep it
    fig.set_layout_engine('none')
    for a in artists:
        a.set_zoom_aspect()
    # the palette of the GIF: the colours of the frame with the first run's largest soil force
    probe = (float(forces[0].t[int(np.nanargmax(np.abs(forces[0].force_kn)))]) if forces
             else float(times[-1]))
    for a in artists:
        a.update(probe)
    fig.canvas.draw()
    palette = _palette(np.asarray(fig.canvas.buffer_rgba())[:, :, :3])
    also = [out.with_suffix('.mp4')] if mp4 and out.suffix.lower() == '.gif' else []
    written = []
    for path in [out, *also]:
        if path.suffix.lower() == '.mp4':
            if not animation.writers.is_available('ffmpeg'):
                if path == out:
                    raise ValueError(f'{out}: MP4 needs ffmpeg, which is not installed')
                print(f'animate: ffmpeg is not installed: no {path.name}', file=sys.stderr)
                continue
            # H.264 in yuv420p (what browsers play) needs even width and height: pad
            writer = animation.FFMpegWriter(fps=fps, codec='libx264', extra_args=[
                '-vf', 'pad=ceil(iw/2)*2:ceil(ih/2)*2', '-pix_fmt', 'yuv420p'])
        else:
            writer = _GifWriter(fps, palette)
        path.parent.mkdir(parents=True, exist_ok=True)
        with writer.saving(fig, str(path), dpi):
            for t in times:
                for a in artists:
                    a.update(float(t))
                writer.grab_frame()
            for _ in range(int(round(hold * fps))):    # identical: a GIF stores them as one
                writer.grab_frame()
        written.append(path)
    return written


class _GifWriter(animation.AbstractMovieWriter):
    """A GIF through Pillow, as matplotlib's ``PillowWriter``, with one palette for every
    frame and no dithering: a pixel that did not change keeps its index, so each frame
    stores only what moved (a third of the size of a palette per frame)."""

    def __init__(self, fps: float, palette: Image.Image) -> None:
        super().__init__(fps=fps)
        self.palette = palette
        self.frames: list[Image.Image] = []

    def setup(self, fig: Figure, outfile: str, dpi: float | None = None) -> None:
        super().setup(fig, outfile, dpi=dpi)
        self.frames = []

    def grab_frame(self, **savefig_kwargs) -> None:
        buf = BytesIO()
        self.fig.savefig(buf, **{**savefig_kwargs, 'format': 'rgba', 'dpi': self.dpi})
        im = Image.frombuffer('RGBA', self.frame_size, buf.getbuffer(), 'raw', 'RGBA', 0, 1)
        self.frames.append(im.convert('RGB').quantize(palette=self.palette,
                                                      dither=Image.Dither.NONE))

    def finish(self) -> None:
        self.frames[0].save(self.outfile, save_all=True, append_images=self.frames[1:],
                            duration=int(round(1000.0 / self.fps)), loop=0)


def _palette(rgb: np.ndarray, n: int = PALETTE_COLOURS) -> Image.Image:
    """A palette image of the ``n`` most frequent colours of ``rgb`` (h, w, 3): the flat
    colours of the figure exactly, the edges' blends to the nearest of them."""
    flat = rgb.reshape(-1, 3).astype(np.uint32)
    codes, counts = np.unique((flat[:, 0] << 16) | (flat[:, 1] << 8) | flat[:, 2],
                              return_counts=True)
    top = codes[np.argsort(counts, kind='stable')[::-1][:n]]
    cols = np.stack([(top >> 16) & 255, (top >> 8) & 255, top & 255], axis=1).astype(np.uint8)
    cols = np.vstack([cols, np.repeat(cols[:1], 256 - len(cols), axis=0)])
    pal = Image.new('P', (1, 1))
    pal.putpalette(cols.ravel().tolist())
    return pal


# -- CLI ------------------------------------------------------------------------------------
def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument('bags', nargs='+', type=Path, metavar='BAG',
                   help='bag directories (or run directories holding bag/), one panel each')
    p.add_argument('--out', type=Path, default=Path('dig.gif'),
                   help='output file, .gif or .mp4 (default dig.gif)')
    p.add_argument('--fps', type=float, default=FPS,
                   help=f'frames per second of the animation (default {FPS:g})')
    p.add_argument('--step', type=float, default=None,
                   help='run time between frames [s] (default 1/fps: real time; larger is '
                        'faster and smaller)')
    p.add_argument('--hold', type=float, default=HOLD_S,
                   help=f'hold the last frame this long [s] (default {HOLD_S:g})')
    p.add_argument('--dpi', type=int, default=DPI,
                   help=f'pixels per inch; a panel is {PANEL_WIDTH:g} in wide (default {DPI})')
    p.add_argument('--mp4', action='store_true',
                   help='also write the .mp4 beside the .gif (needs ffmpeg)')
    p.add_argument('--labels', default=None,
                   help='comma-separated labels, one per bag (default: preset names)')
    p.add_argument('--config', type=Path, default=None, metavar='FILE',
                   help="the runs' parameter file, for bags without a recorded configuration")
    p.add_argument('--namespace', default=None, metavar='NS',
                   help='the loop under /NS (default: the one loop of each bag)')


def run(args: argparse.Namespace) -> int:
    from .cli import _labels
    from .report import load_runs
    t0 = time.perf_counter()
    runs = load_runs(args.bags, _labels(args.labels, len(args.bags)), args.config,
                     args.namespace)
    paths = animate(runs, args.out, fps=args.fps, step=args.step, hold=args.hold,
                    dpi=args.dpi, mp4=args.mp4)
    for path in paths:
        print(f'{path} ({path.stat().st_size / 1024:.0f} kB)')
    print(f'animation written in {time.perf_counter() - t0:.1f} s', file=sys.stderr)
    return 0
