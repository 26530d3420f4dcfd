"""``excavator animate``: GIF frames and timing, bags side by side, a bag without the soil
force topic, the soil force arrow's direction, non-finite states, bad options, MP4."""
from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest
from matplotlib import animation
from PIL import Image

from excavator_control.messages import codec, rosmsg
from excavator_control.messages import bagio
from excavator_control.core import interfaces as itf
from excavator_control.analysis import load_run
from excavator_control.analysis import animate as anim
from excavator_control.messages.config_topics import controller_yaml, plant_yaml
from excavator_control.tools.cli import main as cli_main
from excavator_control.sim.offline import simulate
from excavator_control.core.params import RunConfig
from excavator_control.core.soil import SoilLoad

FORCE_RGB = (0xc0, 0x26, 0x2d)          # animate._FORCE
DPI = 40                                # small frames: quick tests


def _bag(path: Path, duration: float, *, soil: bool = True, preset: str = 'paper_smc') -> Path:
    """A closed-loop run of ``duration`` s (offline.simulate) written with the loop's topics,
    without /plant/soil_force unless ``soil`` (a machine's bag)."""
    cfg = RunConfig(preset=preset).with_overrides({'loop.duration': duration})
    log, plan = simulate(cfg)
    names = list(log.joints)
    t = log.t_ns
    streams = [
        (itf.JOINT_STATES, codec.encode_joint_states(t, names, log.q, log.qd, log.effort)),
        (itf.REFERENCE, codec.encode_joint_states(t, names, log.q_ref, log.qd_ref, log.qdd_ref)),
        (itf.COMMANDS, codec.encode_answers(t, log.tau))]
    if soil:
        streams.insert(1, (itf.SOIL, codec.encode_vector3_stamped(t, log.soil)))
    with bagio.BagWriter(path) as bag:
        bag.write(itf.CONTROLLER_CONFIG, 0, rosmsg.string(controller_yaml(cfg)))
        bag.write(itf.PLANT_CONFIG, 0, rosmsg.string(plant_yaml(cfg.plant)))
        bag.write(itf.TRAJECTORY, 0, rosmsg.joint_trajectory(plan.trajectory))
        for i, ti in enumerate(t.tolist()):
            for topic, msgs in streams:
                bag.write_raw(topic, ti, msgs[i])
    return path


@pytest.fixture(scope='module')
def bags(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp('bags')
    return {'a': _bag(d / 'a', 0.5), 'b': _bag(d / 'b', 0.3, preset='improved_asmc'),
            'nosoil': _bag(d / 'nosoil', 0.5, soil=False)}


def _frames(path: Path) -> tuple[list[np.ndarray], list[int], tuple[int, int]]:
    im = Image.open(path)
    out, durations = [], []
    for k in range(im.n_frames):
        im.seek(k)
        out.append(np.asarray(im.convert('RGB')))
        durations.append(im.info['duration'])
    return out, durations, im.size


def _has(frame: np.ndarray, rgb: tuple[int, int, int]) -> int:
    return int(np.all(frame == np.array(rgb, dtype=np.uint8), axis=2).sum())


def test_gif_has_one_frame_per_step_and_holds_the_last(bags, tmp_path: Path) -> None:
    run = load_run(bags['a'])
    out = anim.animate([run], tmp_path / 'one.gif', fps=10, hold=0, dpi=DPI)[0]
    frames, durations, size = _frames(out)
    assert len(frames) == 6                               # t = 0, 0.1, ..., 0.5 s
    assert durations == [100] * 6
    assert size == (round(anim.PANEL_WIDTH * DPI), frames[0].shape[0])
    assert not np.array_equal(frames[0], frames[-1])      # the arm moved
    # held: the same 6 frames, the last one shown 0.3 s longer (a GIF merges equal frames)
    held = anim.animate([run], tmp_path / 'held.gif', fps=10, hold=0.3, dpi=DPI)[0]
    frames_h, durations_h, _ = _frames(held)
    assert len(frames_h) == 6 and durations_h == [100] * 5 + [400]
    # --step: run time per frame, independent of the frame rate
    fast = anim.animate([run], tmp_path / 'fast.gif', fps=20, step=0.25, hold=0, dpi=DPI)[0]
    frames_f, durations_f, _ = _frames(fast)
    assert len(frames_f) == 3 and durations_f == [50] * 3


def test_frame_times() -> None:
    class R:
        def __init__(self, end_s: float) -> None:
            self.t_ns = np.array([0, round(end_s * 1e9)], dtype=np.int64)
            self.cfg = RunConfig()
            self.trajectory = None
            self.cache: dict = {}
            self.has_config = True
    np.testing.assert_allclose(anim.frame_times([R(7.0)], 0.1), np.arange(71) * 0.1)
    assert len(anim.frame_times([R(0.3), R(0.5)], 0.1)) == 6      # the longest run
    for bad in (0.0, -0.1, math.nan, math.inf):
        with pytest.raises(ValueError, match='frame step must be a positive'):
            anim.frame_times([R(1.0)], bad)


@pytest.mark.slow
def test_side_by_side_and_missing_soil_topic(bags, tmp_path: Path) -> None:
    a, b, nosoil = (load_run(bags[k]) for k in ('a', 'b', 'nosoil'))
    assert a.soil is not None and nosoil.soil is None
    one, _, (w1, _) = _frames(anim.animate([a], tmp_path / 'a.gif', hold=0, dpi=DPI)[0])
    two, _, (w2, _) = _frames(anim.animate([a, b], tmp_path / 'ab.gif', hold=0, dpi=DPI)[0])
    assert w2 == 2 * w1
    assert len(two) == len(one) == 6                      # b (0.3 s) holds its last state
    # the soil force arrow: in the bag with /plant/soil_force, not in the one without
    assert max(_has(f, FORCE_RGB) for f in one) > 10
    none, _, _ = _frames(anim.animate([nosoil], tmp_path / 'n.gif', hold=0, dpi=DPI)[0])
    assert len(none) == 6
    assert max(_has(f, FORCE_RGB) for f in none) == 0
    mixed, _, _ = _frames(anim.animate([nosoil, a], tmp_path / 'na.gif', hold=0, dpi=DPI)[0])
    half = mixed[3].shape[1] // 2
    assert _has(mixed[3][:, :half], FORCE_RGB) == 0 and _has(mixed[3][:, half:], FORCE_RGB) > 10


def test_soil_arrow_is_the_plants_tip_force(bags) -> None:
    """The arrow of the recorded components equals SoilLoad.tip_force of the same force."""
    run = load_run(bags['a'])
    cfg = run.cfg
    load = SoilLoad(cfg.machine, cfg.soil, cfg.planner)
    panel = anim._panel(run)
    for k in (0, 100, 300, 500):
        t = float(run.t[k])
        np.testing.assert_allclose(run.soil[k], load.components(t), rtol=1e-12)
        np.testing.assert_allclose(panel.force[k], load.tip_force(t), rtol=1e-9, atol=1e-6)
        assert panel.force_kn[k] == pytest.approx(load.force(t) / 1000.0)
    assert np.hypot(*panel.force[300]) > 1000.0           # a real force, not zero


def test_non_finite_states_are_not_drawn(bags, tmp_path: Path) -> None:
    run = load_run(bags['a'])
    run.q[200:260, 1] = np.nan
    run.soil[100:150] = np.nan
    panel = anim._panel(run)
    assert not panel.ok[200:260].any() and panel.ok[:200].all() and panel.ok[260:].all()
    assert np.isnan(panel.points[200:260]).all() and np.isfinite(panel.points[:200]).all()
    assert np.isnan(panel.force[100:150]).all()
    frames, _, _ = _frames(anim.animate([run], tmp_path / 'nan.gif', hold=0, dpi=DPI)[0])
    assert len(frames) == 6


@pytest.mark.slow
def test_cli(bags, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / 'cli' / 'dig.gif'
    assert cli_main(['animate', str(bags['a']), str(bags['b']), '--out', str(out),
                     '--fps', '10', '--hold', '0', '--dpi', '40', '--labels', 'SMC,ASMC']) == 0
    assert str(out) in capsys.readouterr().out
    assert Image.open(out).n_frames == 6
    for args, msg in ((['--fps', '0'], r'--fps must be in \(0, 100\]'),
                      (['--hold', '-1'], r'--hold must be in \[0, 60\]'),
                      (['--step', 'nan'], 'frame step must be a positive'),
                      (['--dpi', '5'], r'--dpi must be in \[20, 300\]'),
                      (['--out', str(tmp_path / 'x.png')], 'written as .gif or .mp4'),
                      (['--labels', 'one,two'], 'expected 1 non-empty')):
        base = ['animate', str(bags['a']), '--out', str(tmp_path / 'bad.gif')]
        assert cli_main(base + args) == 2, args
        assert re.search(msg, capsys.readouterr().err), args
    assert not (tmp_path / 'bad.gif').exists()


def test_mp4_where_ffmpeg_exists(bags, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    run = load_run(bags['a'])
    paths = anim.animate([run], tmp_path / 'd.gif', hold=0, dpi=DPI, mp4=True)
    if animation.writers.is_available('ffmpeg'):
        assert paths == [tmp_path / 'd.gif', tmp_path / 'd.mp4']
        assert (tmp_path / 'd.mp4').stat().st_size > 1000
    else:
        assert paths == [tmp_path / 'd.gif']
        assert 'ffmpeg is not installed' in capsys.readouterr().err
        with pytest.raises(ValueError, match='MP4 needs ffmpeg'):
            anim.animate([run], tmp_path / 'd.mp4')


def test_zoom_strip_says_when_the_tip_is_outside(bags) -> None:
    run = load_run(bags['a'])
    panels = [anim._panel(run)]
    xlim, zlim = anim._limits(panels)
    fig, axes, zooms = anim._figure(1, xlim, zlim)
    art = anim._Artists(axes[0], zooms[0], panels[0], xlim, zlim, 1e-4)
    fig.canvas.draw()
    art.set_zoom_aspect()
    art.update(0.3)                # the paper's initial pose: the tip 30 cm below the line
    assert art.z_note.get_text() == 'tip outside the strip (30 cm away)'
    assert panels[0].tip_err_mm[300] == pytest.approx(300, abs=5)
    panels[0].points[:, 4] = panels[0].desired + [0.4, 0.1]     # inside: 1 m x 0.3 m
    art.update(0.3)
    assert art.z_note.get_text() == ''
