"""The actuator from a step response, and a HOLD that holds behind one (pure, no DDS).

* :func:`excavator_control.core.identify.fit_actuator` on synthetic first-order-plus-dead-
  time responses to jittered commands: from the torque itself and from a torque known only
  up to gain and offset (the motion's); what ``excavator bridge check`` makes of them
  (:func:`bridge_judge.identify`, its row, its JSON, the lines for the parameter file).
* The HOLD output 'pose' (:meth:`ControllerCore.hold_torque`) on the simulated plant with
  ``plant.actuator_delay``/``_lag``: told of the actuator it holds the arm and follows a
  step of the held pose; not told, the stiff PD of the ideal machine runs away.
"""
from __future__ import annotations

import cmath
import math

import numpy as np
import pytest

from excavator_control.core.controller import (ASSUMED_ACTUATOR, HOLD_MARGIN, build_controller,
                                               hold_gains)
from excavator_control.core.identify import fit_actuator
from excavator_control.core.params import load_preset
from excavator_control.tools import bridge_judge as bj
from excavator_plant.plant import PlantDiverged, build_plant

H = 0.002


def _response(delay, lag, dur=2.5, step_at=1.0, seed=0, sub=1e-5):
    """Commands every ~2 ms (jittered), a step at ``step_at`` and a wobble after it; the
    torque they make through ``delay`` and ``lag``, simulated on a ``sub`` s grid, seen
    every 2 ms."""
    rng = np.random.default_rng(seed)
    n = int(round(dur / H))
    t_cmd = np.arange(n) * H + rng.uniform(0.0, 3e-4, n)
    u = np.tile([1e5, 3e4, 4e3], (n, 1))
    on = t_cmd > step_at
    u[on] += np.array([1e4, 5e3, 300.0]) * (1 + 0.3 * np.sin(8 * (t_cmd[on, None] - step_at)))
    fine = np.arange(0.0, dur, sub)
    ud = u[np.clip(np.searchsorted(t_cmd, fine - delay, 'right') - 1, 0, None)]
    a = math.exp(-sub / lag) if lag > 0 else 0.0
    x, out = ud[0].copy(), np.empty_like(ud)
    for k in range(len(fine)):
        x = ud[k] + a * (x - ud[k])
        out[k] = x
    t_y = np.arange(0.001, dur, H)
    return t_cmd, u, t_y, out[np.searchsorted(fine, t_y)]


@pytest.mark.parametrize('delay, lag', [(0.04, 0.05), (0.02, 0.1), (0.0, 0.0), (0.1, 0.02),
                                        (0.0, 0.03)])
def test_fit_finds_the_delay_and_lag_of_a_step_response(delay, lag):
    t_cmd, u, t_y, y = _response(delay, lag)
    fit = fit_actuator(t_cmd, u, t_y, y, 0.8, 2.5)
    assert abs(fit.delay - delay) <= 0.002, fit
    assert abs(fit.lag - lag) <= max(0.1 * lag, 0.002), fit
    assert fit.residual < 0.1          # (a torque switching every 2 ms, on a 1 ms grid)


def test_fit_from_a_torque_known_up_to_gain_and_offset():
    """The motion's torque (a nominal model's) is off by a gain and an offset, and noisy."""
    t_cmd, u, t_y, y = _response(0.04, 0.05)
    rng = np.random.default_rng(1)
    y = 0.9 * y + np.array([2e3, -500.0, 50.0]) + rng.normal(0, 1, y.shape) * [300, 150, 10]
    fit = fit_actuator(t_cmd, u, t_y, y, 0.8, 2.5, free_gain=True)
    assert abs(fit.delay - 0.04) <= 0.005 and abs(fit.lag / 0.05 - 1) <= 0.15, fit
    with_gain_one = fit_actuator(t_cmd, u, t_y, y, 0.8, 2.5)
    assert with_gain_one.residual > 3 * fit.residual


def test_fit_refuses_a_torque_that_does_not_change():
    t_cmd = np.arange(100) * H
    with pytest.raises(ValueError, match='did not change'):
        fit_actuator(t_cmd, np.ones((100, 3)), t_cmd, np.ones((100, 3)), 0.05, 0.19)
    with pytest.raises(ValueError, match='too few'):
        fit_actuator(t_cmd[:1], np.ones((1, 3)), t_cmd, np.ones((100, 3)), 0.05, 0.19)


def _recording(effort=True, delay=0.04, lag=0.05):
    """A check's recording of a machine behind ``delay`` and ``lag``: hold 1 s, step 1.5 s."""
    t_cmd, u, t_y, y = _response(delay, lag)
    rec = bj.Recording(('a', 'b', 'c'), H, 3, 0.005)
    rec.phases = {'hold': (0.0, 1.0), 'step': (1.0, 2.5)}
    rec.sent = [bj.Sent(t, 0, tuple(x), 'step' if t >= 1.0 else 'hold')
                for t, x in zip(t_cmd, u)]
    rec.samples = [bj.Sample(t, t, int(round(t * 1e9)) + 10 ** 12, ('a', 'b', 'c'),
                             (0.0, 0.0, 0.0), (0.0, 0.0, 0.0),
                             tuple(e) if effort else None) for t, e in zip(t_y, y)]
    return rec


def test_the_check_identifies_from_the_effort_and_prints_the_parameter_lines():
    rec = _recording()
    bj.identify(rec)
    assert rec.actuator_from == 'effort' and rec.actuator is not None
    assert abs(rec.actuator.delay - 0.04) <= 0.002 and abs(rec.actuator.lag / 0.05 - 1) < 0.1
    row = bj.judge_actuator(rec)
    assert row.ok is True and row.measured.startswith(('delay 3', 'delay 4'))
    doc = bj.report_json([row], rec)
    assert doc['actuator']['delay'] == rec.actuator.delay
    assert doc['actuator']['lag'] == rec.actuator.lag
    lines = bj.actuator_lines(rec.actuator)
    d, lag = f'{rec.actuator.delay:.3f}', f'{rec.actuator.lag:.3f}'
    assert f'    actuator_delay: {d}\n    actuator_lag: {lag}' in lines
    assert '/**/controller:\n  ros__parameters:' in lines
    assert f'--set controller.actuator_delay={d} --set controller.actuator_lag={lag}' in lines


def test_without_effort_the_check_needs_the_motion():
    rec = _recording(effort=False)
    bj.identify(rec)
    assert rec.actuator is None and 'no effort' in rec.actuator_problem
    row = bj.judge_actuator(rec)
    assert row.ok is False and 'no effort' in row.reason
    assert bj.report_json([row], rec)['actuator'] is None


def test_without_effort_the_check_fits_the_motion():
    """States without effort whose motion is the torque's (θ̈ = τ / 1000 per joint, minus an
    offset): the torque the nominal model needs for the motion is fitted."""
    rec = _recording(effort=False)
    t = np.array([s.mono for s in rec.samples])
    tau = np.array(_response(0.04, 0.05)[3])
    qdd = (tau - tau[0]) / 1000.0
    steps = 0.5 * (qdd[1:] + qdd[:-1]) * np.diff(t)[:, None]
    qd = np.concatenate(([np.zeros(3)], np.cumsum(steps, axis=0)))
    for s, v in zip(rec.samples, qd):
        s.qd = tuple(v)
    bj.identify(rec, lambda q, qd, a: tuple(1000.0 * x + 5.0 for x in a))
    assert rec.actuator_from == 'motion', rec.actuator_problem
    assert abs(rec.actuator.delay - 0.04) <= 0.005 and abs(rec.actuator.lag / 0.05 - 1) < 0.2


# -- the HOLD behind an actuator -------------------------------------------------------------
@pytest.mark.parametrize('delay, lag', [(0.04, 0.05), (0.02, 0.1), (0.1, 0.1), (0.0, 0.05),
                                        (0.05, 0.0)])
def test_hold_gains_keep_the_phase_margin_at_crossover(delay, lag):
    kp, kd, ki = hold_gains(delay, lag, 1e3)

    def loop(w):
        s = 1j * w
        return (kp + kd * s + ki / s) * cmath.exp(-delay * s) / ((1 + lag * s) * s * s)
    lo, hi = 1e-3, 1e3                   # |L| falls through 1 at the crossover
    for _ in range(200):
        w = math.sqrt(lo * hi)
        lo, hi = (w, hi) if abs(loop(w)) > 1 else (lo, w)
    margin = math.pi + cmath.phase(loop(w))
    assert margin == pytest.approx(HOLD_MARGIN, abs=1e-6)


def run_hold(delay, lag, told, preload=False, secs=4.0, step=0.005, period=H, nominal=0.9):
    """The pure HOLD on the plant behind ``delay`` and ``lag``, the controller told ``told``
    (paper_smc: nominal model ``nominal`` of the plant's), a step of the held pose at a
    third: (largest joint rate, largest deviation, final motion / step per joint)."""
    cfg = load_preset('paper_smc', {
        'loop.period': period, 'soil.form': 'none', 'plant.actuator_delay': delay,
        'plant.actuator_lag': lag, 'controller.actuator_delay': told[0],
        'controller.actuator_lag': told[1], 'controller.nominal_d': nominal,
        'controller.nominal_c': nominal, 'controller.nominal_g': nominal})
    ctrl = build_controller(cfg.machine, cfg.soil, cfg.planner, cfg.controller)
    plant = build_plant(cfg.machine, cfg.soil, cfg.planner, cfg.plant)
    h, q0 = round(period * 1e9), plant.position
    ctrl.hold_pose = q0
    if preload:
        ctrl.hold_preload(q0, plant.applied)
    fast = dev = 0.0
    n = round(secs / period)
    for k in range(n):
        q, qd = plant.position, plant.velocity
        if k == n // 3:
            ctrl.hold_pose = tuple(x + step for x in q0)
        plant.step(ctrl.hold_torque(q, qd, plant.t_ns), h)
        fast = max(fast, max(map(abs, qd)))
        dev = max(dev, max(abs(a - b) for a, b in zip(q, q0)))
    return fast, dev, [(a - b) / step for a, b in zip(plant.position, q0)]


@pytest.mark.parametrize('delay, lag', [(0.04, 0.05), (0.02, 0.1)])
def test_hold_told_of_the_actuator_keeps_a_delayed_arm_bounded(delay, lag):
    """Told, the HOLD is stable; its integral takes up the nominal model's 10 % (the arm
    sags, bounded, and comes back); preloaded with the torque acting it barely moves."""
    fast, dev, moved = run_hold(delay, lag, (delay, lag))
    assert fast < 0.3 and dev < 0.3, (fast, dev)
    fast, dev, moved = run_hold(delay, lag, (delay, lag), preload=True)
    assert fast < 0.05 and dev < 0.02, (fast, dev)
    assert all(0.7 <= m <= 1.5 for m in moved), moved


def test_hold_for_a_slower_actuator_holds_faster_machines_too():
    """The check's HOLD (designed for 50 ms + 100 ms, the machine's model as configured) on
    the ideal machine and the two delayed ones."""
    for delay, lag in ((0.0, 0.0), (0.04, 0.05), (0.02, 0.1)):
        fast, dev, moved = run_hold(delay, lag, ASSUMED_ACTUATOR, nominal=1.0)
        assert fast < 0.05 and dev < 0.02, (delay, lag, fast, dev)
        assert all(0.7 <= m <= 1.5 for m in moved), (delay, lag, moved)


def test_hold_not_told_of_the_actuator_runs_away():
    """The ideal machine's stiff PD behind 40 ms + 50 ms: what the told HOLD avoids."""
    with pytest.raises(PlantDiverged):
        run_hold(0.04, 0.05, (0.0, 0.0), secs=2.0)
