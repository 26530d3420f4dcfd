"""HOLD output 'pose' on the pure core: the arm stays where HOLD began, with the soil on.

A plant (the simulated excavator, true model and soil) is run by the law of a preset until
``t_hold``, then held for ``hold_s`` with :meth:`ControllerCore.hold_torque` of the measured
state (what the controller commands in HOLD, at every period), then released with a
re-synchronised reference (what the controller does when it leaves HOLD). The tracking
guard on the same loop with the commands applied late (an actuator's lag). Synthetic time:
each period is one call, no clock is read.
"""
from __future__ import annotations

import math

import pytest

from excavator_plant.plant import build_plant
from excavator_control.core.controller import build_controller, build_plan, period_ns
from excavator_control.core.params import load_preset

#: bound of the torque step at release documented in docs/FAULTS.md [N m]
RELEASE_STEP_MAX = (25e3, 10e3, 5e3)
#: the arm stays this close to the pose where HOLD began [rad] (the requirement: 10 mrad)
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


def run_silence(preset: str, period: float, t_silence: float, silence_s: float,
                stale_periods: int = 3) -> tuple[float, list[float]]:
    """The machine goes silent at ``t_silence`` for ``silence_s``: the plant keeps the last
    command for ``stale_periods`` periods (until the watchdog holds), then the controller
    commands :meth:`ControllerCore.hold_coast` every period (no state comes); then the
    states return and the controller resumes (re-synchronised). Returns (largest deviation
    from the pose where HOLD began, torque step at the resume)."""
    cfg = load_preset(preset, {'loop.period': period})
    ctrl = build_controller(cfg.machine, cfg.soil, cfg.planner, cfg.controller)
    plant = build_plant(cfg.machine, cfg.soil, cfg.planner, cfg.plant)
    ctrl.set_trajectory(build_plan(cfg).trajectory)
    h = period_ns(cfg)
    start, end = round(t_silence * 1e9), round((t_silence + silence_s) * 1e9)
    last = None                      # (q, qd, tau, t) of the last state answered
    dev, held, q_hold = 0.0, None, None
    while True:
        t, q, qd = plant.t_ns, plant.position, plant.velocity
        if t < start:
            tau = ctrl.step(t, q, qd)[0].tau
            last = (q, qd, tau, t)
        elif t < end:
            if t >= last[3] + stale_periods * h:
                if held is None:                             # the watchdog holds
                    ctrl.hold_begin(*last)
                    q_hold = q
                tau = held = ctrl.hold_coast(t)
                dev = max(dev, max(abs(a - b) for a, b in zip(q, q_hold)))
            else:
                tau = last[2]                                # the machine's ZOH
        else:
            ctrl.resync(t, q, qd)
            out, _ = ctrl.step(t, q, qd)
            return dev, [a - b for a, b in zip(out.tau, held)]
        plant.step(tau, h)


#: without states the arm is held open-loop on the nominal model: a light bucket drifts with
#: the model's error (docs/FAULTS.md); over 0.5 s of silence at most this far [rad]
LONG_SILENCE_DRIFT_MAX = 0.1


@pytest.mark.parametrize('preset', ['paper_smc', 'paper_asmc', 'improved_asmc'])
@pytest.mark.parametrize('period', [0.001, 0.002, 0.005])
@pytest.mark.parametrize('t_silence,silence_s', [(2.0, 0.1), (3.0, 0.1), (4.5, 0.1),
                                                 (4.5, 0.5)])
def test_a_silent_machine_is_braked_and_held_on_the_prediction(preset, period, t_silence,
                                                               silence_s):
    dev, step = run_silence(preset, period, t_silence, silence_s)
    bound = HOLD_DEVIATION_MAX if silence_s <= 0.1 else LONG_SILENCE_DRIFT_MAX
    assert dev <= bound, f'{1e3 * dev:.2f} mrad from the pose where HOLD began'
    assert all(abs(d) <= b for d, b in zip(step, RELEASE_STEP_MAX)), step


def test_the_prediction_brakes_what_a_stale_velocity_would_not(monkeypatch):
    """The check above can fail: without the prediction (the PD on the last measured
    state, stale velocity and all, as every period's output) a 100 ms silence while the
    arm moves fast leaves it further off, or steps the torque more at the resume."""
    from excavator_control.core.controller import ControllerCore

    def stale(self, t_ns):
        q, qd, _, _ = self._hold_x
        self.hold_pose = self.hold_pose or q
        return self.hold_torque(q, qd, None)
    monkeypatch.setattr(ControllerCore, 'hold_coast', stale)
    dev, step = run_silence('paper_smc', 0.002, 2.0, 0.1)
    assert dev > HOLD_DEVIATION_MAX or any(abs(d) > b for d, b in zip(step, RELEASE_STEP_MAX))


def run_delayed(preset: str, delay_periods: int, guard: bool) -> tuple[float | None, float, str]:
    """The preset's law on a machine that applies each command ``delay_periods`` periods late
    (an actuator's lag), supervised (lockstep, synthetic time; ``guard``: the default tracking
    guard): (stamp [s] of the guard's HOLD or None, the largest tracking error until then
    [rad], the HOLD reason)."""
    import collections
    from excavator_control.core.supervisor import Action, Supervisor
    cfg = load_preset(preset)
    c = cfg.controller
    ctrl = build_controller(cfg.machine, cfg.soil, cfg.planner, c)
    plant = build_plant(cfg.machine, cfg.soil, cfg.planner, cfg.plant)
    ctrl.set_trajectory(build_plan(cfg).trajectory)
    h = period_ns(cfg)
    sup = Supervisor(h, c.stale_periods, c.position_min, c.position_max, lockstep=True,
                     guard=cfg.guard if guard else None, velocity_max=c.velocity_max)
    sup.activate()
    lag = collections.deque([(0.0, 0.0, 0.0)] * delay_periods)
    err = 0.0
    for _ in range(round(cfg.loop.duration / cfg.loop.period)):
        t, q, qd = plant.t_ns, plant.position, plant.velocity
        assert sup.on_state(t, t, q, qd).action == Action.STEP
        out, _ = ctrl.step(t, q, qd)
        err = max(err, max(abs(x) for x in out.e))
        g = sup.track(t, t, out.e, qd)
        if g.entered:
            return t / 1e9, err, g.reason
        lag.append(out.tau)
        plant.step(lag.popleft(), h)
    return None, err, ''


def test_the_tracking_guard_holds_a_law_that_loses_the_arm_on_a_delayed_machine():
    """improved_asmc with its commands applied 40 ms late loses the arm (3.4 rad off its
    reference within the run); the default guard holds half a second in, while the error is
    below 0.4 rad (0.36 measured)."""
    t_hold, err, reason = run_delayed('improved_asmc', 40, guard=True)
    assert t_hold is not None and t_hold < 1.0 and err < 0.4, (t_hold, err)
    assert reason.startswith('tracking guard: joint ')


def test_without_the_guard_the_delayed_machine_loses_the_arm():
    """The check above can fail: unguarded, the same run ends more than 1 rad off."""
    t_hold, err, _ = run_delayed('improved_asmc', 40, guard=False)
    assert t_hold is None and err > 1.0, err


@pytest.mark.parametrize('preset', ['paper_smc', 'paper_asmc', 'improved_asmc'])
def test_a_machine_20_ms_late_does_not_trip_the_guard(preset):
    """20 ms of actuator lag (20 periods at 1 ms): the laws still track, the guard holds
    nothing."""
    t_hold, err, _ = run_delayed(preset, 20, guard=True)
    assert t_hold is None, (t_hold, err)


def run_hold_from_rest(told: tuple, assumed: tuple | None, soil: str,
                       seconds: float = 3.0) -> tuple[float, float]:
    """HOLD from t = 0 on the machine with 40 ms delay and 50 ms lag (2 ms, synthetic time),
    the controller told ``told`` (delay, lag) and HOLD designed for ``assumed`` where it is
    told of none: (fastest joint [rad/s], largest drift from the pose [rad]); inf where the
    plant stops."""
    from excavator_plant.plant import PlantDiverged
    cfg = load_preset('improved_asmc', {
        'loop.period': 0.002, 'plant.actuator_delay': 0.04, 'plant.actuator_lag': 0.05,
        'soil.form': soil, 'controller.actuator_delay': told[0],
        'controller.actuator_lag': told[1]})
    ctrl = build_controller(cfg.machine, cfg.soil, cfg.planner, cfg.controller)
    ctrl.set_trajectory(build_plan(cfg).trajectory)
    plant = build_plant(cfg.machine, cfg.soil, cfg.planner, cfg.plant)
    ctrl.hold_assumed = assumed
    ctrl.hold_begin(plant.position, plant.velocity, None, 0)
    q0, rate, drift = plant.position, 0.0, 0.0
    try:
        for _ in range(round(seconds / 0.002)):
            t, q, qd = plant.t_ns, plant.position, plant.velocity
            rate = max(rate, max(abs(x) for x in qd))
            drift = max(drift, max(abs(a - b) for a, b in zip(q, q0)))
            plant.step(ctrl.hold_torque(q, qd, t), period_ns(cfg))
    except PlantDiverged:
        return math.inf, math.inf
    return rate, drift


def test_hold_told_of_the_actuator_holds_the_delayed_arm_as_the_soil_load_grows():
    """Told of the machine's delay and lag, HOLD (its PID, the soil's torque taken where the
    output acts) keeps the arm below 0.6 rad/s within 0.5 rad of its pose over 3 s while the
    soil load grows to 23 kN m on the bucket (0.50 rad/s, 0.43 rad measured, both within
    the first 2 s: its integral takes the nominal soil's and gravity's errors slowly); the
    stiff PD for an ideal machine, told of nothing, loses it."""
    rate, drift = run_hold_from_rest((0.04, 0.05), None, 'paper')
    assert rate < 0.6 and drift < 0.5, (rate, drift)
    assert run_hold_from_rest((0.0, 0.0), None, 'paper')[0] == math.inf


def test_after_the_guard_hold_is_designed_for_the_assumed_actuator():
    """The guard held a law told of no actuator: HOLD's PID is designed for
    ASSUMED_ACTUATOR from then on, the law's learned terms reset; that HOLD holds the
    40 + 50 ms arm (without soil) where the configured PD loses it."""
    from excavator_control.core.controller import ASSUMED_ACTUATOR
    cfg = load_preset('improved_asmc')
    ctrl = build_controller(cfg.machine, cfg.soil, cfg.planner, cfg.controller)
    ctrl.hold_begin(cfg.plant.initial_position, (0.0, 0.0, 0.0), None, None)
    ctrl.law.state.estimate = [1e4, 1e3, 1e3]
    assert ctrl.hold_pd() is None
    ctrl.guard_held()
    assert ctrl.hold_pd()[4] == ASSUMED_ACTUATOR and ctrl.law.state.estimate == [0.0] * 3
    rate, drift = run_hold_from_rest((0.0, 0.0), ASSUMED_ACTUATOR, 'none')
    assert rate < 0.1 and drift < 0.1, (rate, drift)
    assert run_hold_from_rest((0.0, 0.0), None, 'none')[0] == math.inf
