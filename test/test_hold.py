"""HOLD output 'pose' on the pure core: the arm stays where HOLD began, with the soil on.

A plant (the simulated excavator, true model and soil) is run by the law of a preset until
``t_hold``, then held for ``hold_s`` with :meth:`ControllerCore.hold_torque` of the measured
state (what the controller commands in HOLD, at every period), then released with a
re-synchronised reference (what the controller does when it leaves HOLD). Synthetic time:
each period is one call, no clock is read.
"""
from __future__ import annotations

import pytest

from excavator_control.loop import build_controller, build_plan, build_plant, period_ns
from excavator_control.params import load_preset

#: bound of the torque step at release documented in docs/FAULTS.md [N m]
RELEASE_STEP_MAX = (25e3, 10e3, 5e3)
#: the arm stays this close to the pose where HOLD began [rad] (issue: 10 mrad)
HOLD_DEVIATION_MAX = 0.010


def run_hold(preset: str, period: float, t_hold: float, hold_s: float,
             hold_output: str = 'pose') -> tuple[float, list[float]]:
    """(largest joint deviation from the pose where HOLD began, torque step at release)."""
    cfg = load_preset(preset, {'loop.period': period,
                               'controller.hold_output': hold_output})
    ctrl = build_controller(cfg.machine, cfg.soil, cfg.planner, cfg.controller)
    plant = build_plant(cfg.machine, cfg.soil, cfg.planner, cfg.plant)
    ctrl.set_trajectory(build_plan(cfg).trajectory)
    h = period_ns(cfg)
    start, end = round(t_hold * 1e9), round((t_hold + hold_s) * 1e9)
    q_h = None
    dev = 0.0
    held = None
    while plant.t_ns <= end:
        t, q, qd = plant.t_ns, plant.position, plant.velocity
        if start <= t < end:
            if q_h is None:
                q_h, ctrl.hold_pose = q, q
            tau = held = ctrl.hold_torque(q, qd, t)
            dev = max(dev, max(abs(a - b) for a, b in zip(q, q_h)))
        elif held is not None:
            ctrl.resync(t, q, qd)
            out, _ = ctrl.step(t, q, qd)
            return dev, [a - b for a, b in zip(out.tau, held)]
        else:
            tau = ctrl.step(t, q, qd)[0].tau
        plant.step(tau, h)
    raise AssertionError('the run ended before the release')


@pytest.mark.parametrize('preset', ['paper_smc', 'paper_asmc', 'improved_asmc'])
@pytest.mark.parametrize('period', [0.001, 0.002, 0.01])
@pytest.mark.parametrize('t_hold,hold_s', [(2.0, 0.1), (3.0, 0.1), (3.0, 1.0), (4.5, 1.0)])
def test_pose_hold_keeps_the_arm_while_digging(preset, period, t_hold, hold_s):
    dev, step = run_hold(preset, period, t_hold, hold_s)
    assert dev <= HOLD_DEVIATION_MAX, f'{1e3 * dev:.2f} mrad from the pose where HOLD began'
    assert all(abs(d) <= b for d, b in zip(step, RELEASE_STEP_MAX)), step


@pytest.mark.parametrize('hold_output', ['gravity', 'zero'])
def test_the_other_hold_outputs_let_a_digging_arm_drift(hold_output):
    """The check above can fail: gravity compensation alone (or nothing) does not hold."""
    dev, _ = run_hold('paper_smc', 0.001, 3.0, 0.1, hold_output)
    assert dev > HOLD_DEVIATION_MAX
