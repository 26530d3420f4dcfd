"""Supervisor and re-synchronisation: synthetic time, no clock, no ROS."""
from __future__ import annotations

import math

import pytest

from excavator_control.core.controller import build_controller, build_plan
from excavator_control.core.params import ParameterError, load_preset
from excavator_control.core.supervisor import Mode, Supervisor

LIMITS = ((-1.0, -3.0, -3.0), (1.0, 0.0, 0.0))


def make(period: float = 0.001, stale: int = 3) -> Supervisor:
    return Supervisor(period, stale, *LIMITS)


def test_waits_then_runs() -> None:
    sup = make()
    assert sup.check(0.0) == Mode.WAITING
    assert sup.on_state(0.0, (0.1, -0.6, -1.2)) == 'run'
    assert sup.mode == Mode.RUN


@pytest.mark.parametrize('stale', [1, 3, 10])
def test_stale_state_holds_after_the_configured_periods(stale: int) -> None:
    sup = make(stale=stale)
    sup.on_state(0.0, (0.1, -0.6, -1.2))
    assert sup.check(stale * 0.001 - 1e-6) == Mode.RUN
    assert sup.check(stale * 0.001 + 1e-6) == Mode.HOLD
    assert 'no valid /joint_states' in sup.reason
    # leaves HOLD only on a fresh valid state, and says so
    assert sup.on_state(1.0, (0.1, -0.6, -1.2)) == 'resume'
    assert sup.mode == Mode.RUN and sup.holds == 1


def test_estop_holds_until_released() -> None:
    sup = make()
    sup.on_state(0.0, (0.1, -0.6, -1.2))
    sup.set_estop(True)
    assert sup.mode == Mode.HOLD and sup.reason == 'emergency stop'
    assert sup.on_state(0.001, (0.1, -0.6, -1.2)) == 'hold'
    sup.set_estop(False)
    assert sup.mode == Mode.HOLD          # released, but no fresh state yet
    assert sup.on_state(0.002, (0.1, -0.6, -1.2)) == 'resume'


def test_joint_limit_holds() -> None:
    sup = make()
    assert sup.on_state(0.0, (1.5, -0.6, -1.2)) == 'hold'
    assert 'joint 0' in sup.reason and 'outside its limits' in sup.reason


def test_limits_must_be_ordered() -> None:
    with pytest.raises(ParameterError, match='position_min must be below position_max'):
        load_preset('paper_smc', {'controller.position_min': [1.0, 0.0, 0.0],
                                  'controller.position_max': [0.0, 1.0, 1.0]})


def _controller(**sets: object):
    cfg = load_preset('paper_asmc', {f'controller.{k}': v for k, v in sets.items()})
    core = build_controller(cfg.machine, cfg.soil, cfg.planner, cfg.controller)
    core.set_trajectory(build_plan(cfg).trajectory)
    return core


@pytest.mark.parametrize('blend', [0.5, 0.3, 0.7, 0.123])
def test_resync_zeroes_the_error_and_blends_back_onto_the_plan(blend: float) -> None:
    core = _controller(resume_blend=blend)
    t0 = 2_000_000_000
    plan_p, plan_v, _ = core.sampler.sample(t0)
    q = tuple(p + 0.05 for p in plan_p)
    qd = tuple(v - 0.1 for v in plan_v)
    core.resync(t0, q, qd)
    out, ref = core.step(t0, q, qd)
    assert out.e == (0.0, 0.0, 0.0) and out.s == (0.0, 0.0, 0.0)
    # halfway the offset is still there, after the blend it is gone; the blend lasts
    # resume_blend, or longer where 0.05 rad in that time would be too fast
    dur = max(blend, core.blend_time((0.05, 0.05, 0.05)))
    assert dur == blend or blend < 0.34
    half = int(dur * 5e8)
    _, ref_mid = core.step(t0 + half, q, qd)
    assert abs(ref_mid[0][0] - core.sampler.sample(t0 + half)[0][0]) > 1e-3
    _, ref_end = core.step(t0 + int(dur * 1e9) + 1, q, qd)
    assert ref_end[0] == core.sampler.sample(t0 + int(dur * 1e9) + 1)[0]


@pytest.mark.parametrize('law, blend', [('smc', 0.3), ('smc', 0.7), ('asmc', 0.3)])
def test_resync_is_exact_at_random_resumes(law: str, blend: float) -> None:
    """s = 0 exactly at the resumed state for any blend duration, pose and time (formerly
    |s| ~ 1e-16 in 15-20 % of resumes, and sign(s) then added +-Ks)."""
    import random
    rnd = random.Random(7)
    core = _controller(resume_blend=blend, law=law)
    for _ in range(500):
        t0 = rnd.randrange(0, 7_000_000_000)
        p, v, _ = core.sampler.sample(t0)
        q = tuple(a + rnd.uniform(-0.2, 0.2) for a in p)
        qd = tuple(a + rnd.uniform(-0.5, 0.5) for a in v)
        core.resync(t0, q, qd)
        out, _ = core.step(t0, q, qd)
        assert out.s == (0.0, 0.0, 0.0), (t0, q, qd, out.s)


@pytest.mark.parametrize('mode', ['pose', 'gravity', 'zero', 'silent'])
def test_hold_output(mode: str) -> None:
    core = _controller(hold_output=mode)
    q = (0.2, -0.7, -1.1)
    out = core.hold_torque(q)
    if mode == 'pose':
        # nominal gravity (+ soil: none at t=None) + the PD on the pose of the first call
        g = core.law.nominal.model.gravity(q)
        assert out == pytest.approx(tuple(0.9 * x for x in g), rel=1e-15)
        p = core.law.params
        moved = core.hold_torque((0.21, -0.7, -1.1), (0.1, 0.0, 0.0))
        g2 = core.law.nominal.model.gravity((0.21, -0.7, -1.1))
        assert moved[0] == pytest.approx(0.9 * g2[0] - 0.01 * p.hold_kp[0] - 0.1 * p.hold_kd[0],
                                         rel=1e-12)
    elif mode == 'silent':
        assert out is None
    elif mode == 'zero':
        assert out == (0.0, 0.0, 0.0)
    else:
        g = core.law.nominal.model.gravity(q)
        assert out == pytest.approx(tuple(0.9 * x for x in g), rel=1e-15)
        assert all(math.isfinite(x) for x in out)


def test_states_that_are_never_usable_hold_with_the_reason() -> None:
    sup = make(stale=3)
    assert sup.check_unusable(0.0025, 0.0, 'names: missing [boom_joint]') == Mode.WAITING
    assert sup.check_unusable(0.0031, 0.0, 'names: missing [boom_joint]') == Mode.HOLD
    assert sup.reason.startswith('no usable /joint_states for 0.003 s') and \
        sup.reason.endswith('names: missing [boom_joint]')
    assert sup.on_state(0.01, (0.1, -0.6, -1.2)) == 'resume'


def test_the_watchdog_reason_names_the_last_rejection() -> None:
    sup = make(stale=3)
    sup.on_state(0.0, (0.1, -0.6, -1.2))
    sup.check(0.004, '5 state(s) received but not usable, the last: stamp_jump: ...')
    assert sup.mode == Mode.HOLD and sup.reason.endswith('the last: stamp_jump: ...')


@pytest.mark.parametrize('sec,nanosec,problem', [
    (0, 0, None), (1, 999_999_999, None), (-1, 0, 'negative stamp'),
    (5, 1_000_000_000, 'nanosec = 1000000000 is not below 1e9'),
    (5, 4294967295, 'nanosec = 4294967295')])
def test_stamp_problem(sec: int, nanosec: int, problem: str | None) -> None:
    from excavator_control.core.supervisor import stamp_problem
    got = stamp_problem(sec, nanosec)
    assert got is None if problem is None else problem in got


def test_step_problem() -> None:
    from excavator_control.core.supervisor import step_problem
    assert step_problem(3_000_000, None, 3_000_000) is None
    assert step_problem(3_000_000, 0, 3_000_000) is None
    why = step_problem(3_000_001, 0, 3_000_000)
    assert 'after the last accepted state (at most 0.003 s)' in why


MS_NS = 1_000_000


def test_stamp_gate_lockstep_bounds_the_step_after_the_last_accepted_state() -> None:
    from excavator_control.core.supervisor import StampGate
    gate = StampGate(3 * MS_NS, realtime=False)
    gate.accept(0, 123)
    assert gate.check(3 * MS_NS, 0, False) is None
    assert 'at most 0.003 s' in gate.check(60_000 * MS_NS, 0, False)
    assert gate.check(1 * MS_NS, 10**12, False) is None        # wall time does not matter


def test_stamp_gate_realtime_lost_states_pass_future_stamps_never() -> None:
    """States every 2 ms in the machine's clock (offset 5000 s from ours), delivered with
    0-4 ms of latency; 20 states lost on the way; then one from 60 s ahead, repeatedly."""
    from excavator_control.core.supervisor import StampGate
    gate = StampGate(6 * MS_NS, realtime=True)
    off = 5_000_000 * MS_NS
    for k in range(100):
        if 40 <= k < 60:
            continue                                         # lost: a 42 ms gap in stamps
        t = off + 2 * k * MS_NS
        arrival = 2 * k * MS_NS + (k * 7 % 5) * MS_NS
        assert gate.check(t, arrival, False) is None, k
        gate.accept(t, arrival)
    for i in range(50):                                      # never, however often
        why = gate.check(off + 60_000 * MS_NS, 200 * MS_NS + i, False)
        assert why and 'ahead of the machine' in why
        assert gate.check(off + 200 * MS_NS + 2 * i * MS_NS, 200 * MS_NS + 2 * i * MS_NS,
                          False) is None


def test_stamp_gate_realtime_reanchors_a_stepped_clock_while_holding() -> None:
    from excavator_control.core.supervisor import StampGate
    gate = StampGate(6 * MS_NS, realtime=True)
    gate.accept(0, 0)
    step = 3_600_000 * MS_NS                                 # the machine's clock: +1 h
    assert gate.check(step + 2 * MS_NS, 2 * MS_NS, True)     # one alone is refused
    assert gate.check(step + 4 * MS_NS, 4 * MS_NS, False)    # not while running
    assert gate.check(step + 6 * MS_NS, 6 * MS_NS, True) is None   # consistent, holding
    gate.accept(step + 6 * MS_NS, 6 * MS_NS)
    assert gate.check(step + 8 * MS_NS, 8 * MS_NS, False) is None
    assert gate.check(step + 8 * MS_NS + 60_000 * MS_NS, 10 * MS_NS, False)


def test_stamp_gate_lockstep_reanchors_after_a_stray_old_state_while_holding() -> None:
    """One old valid state in HOLD is taken for a restarted plant; the plant's next states
    (the same state published again, then its successors) re-anchor the gate."""
    from excavator_control.core.supervisor import StampGate
    gate = StampGate(3 * MS_NS, realtime=False)
    gate.accept(4_420 * MS_NS, 0)
    gate.accept(100 * MS_NS, 0, restart=True)               # the stray old state
    assert gate.check(4_421 * MS_NS, 0, True)               # the plant's: refused once
    assert gate.check(4_421 * MS_NS, 0, False)              # running: never re-anchored
    assert gate.check(4_421 * MS_NS, 0, True) is None       # again, agreeing, holding
    gate.accept(4_421 * MS_NS, 0)
    assert gate.check(4_422 * MS_NS, 0, False) is None
