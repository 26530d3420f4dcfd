"""The supervisor's decisions (docs/FAULTS.md, "How the controller reacts") on synthetic time:
no clock, no ROS, one test per reaction."""
from __future__ import annotations

import pytest

from excavator_control.core.params import GuardParams, ParameterError, load_preset
from excavator_control.core.supervisor import (LOCKSTEP_MIN_S, REALTIME_MIN_S, Action, Mode,
                                               StampGate, Supervisor, stamp_problem,
                                               step_problem)

MS = 1_000_000
LIMITS = ((-1.0, -3.0, -3.0), (1.0, 0.0, 0.0))
Q, QD = (0.1, -0.6, -1.2), (0.0, 0.0, 0.0)
OUTSIDE = (1.5, -0.6, -1.2)
T0 = 1_000 * MS                      # steady clock at the first state


def make(lockstep: bool = True, stale: int = 3, end_ns: int | None = None,
         floor: float = 0.0) -> Supervisor:
    sup = Supervisor(MS, stale, *LIMITS, lockstep=lockstep, end_ns=end_ns,
                     lockstep_min=floor, realtime_min=floor)
    sup.activate()
    return sup


def run(sup: Supervisor, k0: int, k1: int, lag: int = 0) -> None:
    """States k0 .. k1-1, stamped k ms, arriving at T0 + k ms + lag: each one steps the law."""
    for k in range(k0, k1):
        d = sup.on_state(k * MS, T0 + k * MS + lag, Q, QD)
        assert d.action == Action.STEP, (k, d)


def stale_hold(sup: Supervisor, at: int):
    """The watchdog at steady ``at``: HOLD entered, HOLD output."""
    assert sup.stale(at)
    d = sup.check(at)
    assert d.entered and d.action == Action.HOLD_OUTPUT and sup.mode == Mode.HOLD, d
    return d


# -- start ------------------------------------------------------------------------------
def test_nothing_is_commanded_before_the_first_state():
    sup = make()
    assert sup.mode == Mode.WAITING and sup.wake_ns() is None
    assert sup.check(T0 + 10**12).action == Action.NONE and not sup.stale(T0 + 10**12)


def test_the_first_valid_state_steps_the_law_and_arms_the_watchdog():
    sup = make()
    d = sup.on_state(0, T0, Q, QD)
    assert d.action == Action.STEP and not (d.start or d.resync or d.resumed)
    assert sup.mode == Mode.RUN and sup.armed and sup.wake_ns() == T0 + 3 * MS + 1000


def test_realtime_the_first_state_after_activation_starts_the_plan():
    sup = make(lockstep=False)
    assert sup.on_state(5 * MS, T0, Q, QD).start
    assert not sup.on_state(6 * MS, T0 + MS, Q, QD).start
    sup.deactivate()
    sup.activate()                                       # a later activation starts again
    assert sup.on_state(7 * MS, T0 + 2 * MS, Q, QD).start


def test_realtime_start_after_an_emergency_stop_before_the_first_state_is_no_resume():
    sup = make(lockstep=False)
    sup.set_estop(True, T0)
    assert sup.on_state(0, T0, Q, QD).action == Action.HOLD
    sup.set_estop(False, T0 + MS)
    d = sup.on_state(MS, T0 + MS, Q, QD)
    assert d.action == Action.STEP and d.start and not d.resumed and sup.resumes == 0


# -- watchdog ----------------------------------------------------------------------------
@pytest.mark.parametrize('stale', [1, 3, 10])
def test_the_watchdog_holds_after_stale_periods_without_a_valid_state(stale):
    sup = make(stale=stale)
    run(sup, 0, 5)
    last = T0 + 4 * MS
    assert not sup.stale(last + stale * MS)
    assert sup.check(last + stale * MS).action == Action.NONE
    d = stale_hold(sup, last + stale * MS + 1)
    assert d.reason.startswith(f'no valid /joint_states for {stale / 1000:.3f} s')
    assert d.t_ns == 4 * MS + stale * MS + 1       # the machine's time, estimated from ours
    assert d.event['machine_ns'] == d.t_ns and d.event['stamp_ns'] == 4 * MS
    assert d.event['since_state_ms'] == pytest.approx(stale + 1e-6)
    assert sup.stale_latency_max_ns == stale * MS + 1


def test_the_lockstep_watchdog_deadline_is_at_least_lockstep_min():
    sup = Supervisor(MS, 3, *LIMITS, lockstep=True)          # default floor 0.05 s
    assert sup.timeout_ns == int(LOCKSTEP_MIN_S * 1e9)
    sup.activate()
    run(sup, 0, 1)
    assert not sup.stale(T0 + 50 * MS)
    stale_hold(sup, T0 + 50 * MS + 1)


def test_the_realtime_watchdog_deadline_is_at_least_realtime_min():
    sup = Supervisor(MS, 3, *LIMITS, lockstep=False)         # default floor 0.02 s
    assert sup.timeout_ns == int(REALTIME_MIN_S * 1e9)
    assert Supervisor(MS, 30, *LIMITS, lockstep=False).timeout_ns == 30 * MS  # above it
    assert Supervisor(MS, 3, *LIMITS, lockstep=False, realtime_min=0.0).timeout_ns == 3 * MS


@pytest.mark.parametrize('name', ['lockstep_min', 'realtime_min'])
@pytest.mark.parametrize('value', [-0.001, 1.5, float('nan'), float('inf')])
def test_a_watchdog_floor_outside_0_to_1_s_is_refused(name, value):
    with pytest.raises(ParameterError, match=f'watchdog.{name} must be within'):
        Supervisor(MS, 3, *LIMITS, lockstep=True, **{name: value})


def test_the_watchdog_reason_names_the_last_rejection():
    sup = make()
    run(sup, 0, 1)
    assert sup.on_state(60_000 * MS, T0 + MS, Q, QD).action == Action.REJECT
    d = stale_hold(sup, T0 + 4 * MS)
    assert d.reason.endswith('; 1 state(s) received but not usable, the last: stamp_jump: '
                             'stamp 60000000000 ns is 60 s after the last accepted state '
                             '(at most 0.003 s)')


def test_states_that_are_never_usable_hold_with_the_reason():
    sup = make()
    sup.reject(T0, 'names', 'missing [boom_joint]')
    assert sup.wake_ns() == T0 + 3 * MS + 1000
    assert sup.check(T0 + 3 * MS).action == Action.NONE
    d = sup.check(T0 + 3 * MS + 1)
    assert d.entered and sup.mode == Mode.HOLD
    assert d.action == Action.NONE                           # no pose: nothing to publish
    assert d.reason.startswith('no usable /joint_states for 0.003 s') and \
        d.reason.endswith('1 state(s), the last: names: missing [boom_joint]')
    assert sup.on_state(0, T0 + 5 * MS, Q, QD).resumed


def test_deactivation_disarms_the_watchdog():
    sup = make()
    run(sup, 0, 1)
    sup.deactivate()
    assert not sup.stale(T0 + 10**9) and sup.check(T0 + 10**9).action == Action.NONE


def test_lockstep_the_watchdog_is_disarmed_after_the_final_state():
    sup = make(end_ns=10 * MS)
    run(sup, 0, 11)
    assert not sup.armed and sup.wake_ns() is None
    assert sup.check(T0 + 10**10).action == Action.NONE and sup.mode == Mode.RUN


def test_realtime_the_watchdog_stays_armed_after_the_final_state():
    sup = make(lockstep=False, end_ns=10 * MS)
    run(sup, 0, 11)
    stale_hold(sup, T0 + 14 * MS)


def test_lockstep_a_restarted_plant_after_the_final_state_is_accepted():
    sup = make(end_ns=10 * MS)
    run(sup, 0, 11)
    d = sup.on_state(0, T0 + 2000 * MS, Q, QD)
    assert d.action == Action.STEP and d.restart and d.resync and sup.restarts == 1
    assert sup.armed                                          # a new run: armed again


# -- HOLD output ---------------------------------------------------------------------------
def test_hold_output_every_period_when_no_state_is_answered():
    sup = make()
    run(sup, 0, 1)
    at = T0 + 3 * MS + 1
    stale_hold(sup, at)
    assert sup.wake_ns() == at + MS
    assert sup.check(at + MS - 1).action == Action.NONE
    outs = [sup.check(at + k * MS) for k in range(1, 5)]
    assert [d.action for d in outs] == [Action.HOLD_OUTPUT] * 4
    assert not any(d.entered for d in outs)
    assert [d.t_ns for d in outs] == [k * MS + 3 * MS + 1 for k in range(1, 5)]


def test_a_late_hold_output_is_not_followed_by_a_burst():
    sup = make()
    run(sup, 0, 1)
    at = T0 + 3 * MS + 1
    stale_hold(sup, at)
    assert sup.check(at + 10 * MS).action == Action.HOLD_OUTPUT     # 9 periods late
    assert sup.wake_ns() == at + 11 * MS
    assert sup.check(at + 10 * MS + 1).action == Action.NONE


def test_a_state_answered_in_hold_postpones_the_hold_output_by_a_period():
    sup = make()
    run(sup, 0, 1)
    sup.set_estop(True, T0 + MS // 2)
    assert sup.on_state(MS, T0 + 2 * MS, Q, QD).action == Action.HOLD
    assert sup.wake_ns() == T0 + 3 * MS
    assert sup.check(T0 + 3 * MS - 1).action == Action.NONE
    assert sup.check(T0 + 3 * MS).action == Action.HOLD_OUTPUT


def test_no_hold_output_while_inactive():
    sup = make()
    run(sup, 0, 1)
    sup.set_estop(True, T0 + MS)
    sup.deactivate()
    d = sup.check(T0 + 10 * MS)
    assert d.action == Action.NONE and sup.mode == Mode.HOLD


# -- emergency stop ----------------------------------------------------------------------
def test_an_emergency_stop_holds_at_once_with_hold_output():
    sup = make()
    run(sup, 0, 3)
    d = sup.set_estop(True, T0 + 2 * MS + 300)
    assert d.entered and d.action == Action.HOLD_OUTPUT and d.reason == 'emergency stop'
    assert d.t_ns == 2 * MS + 300 and sup.estops == 1 and sup.holds == 1


def test_states_during_an_emergency_stop_are_answered_with_the_hold_torque():
    sup = make()
    run(sup, 0, 1)
    sup.set_estop(True, T0)
    for k in range(1, 4):
        d = sup.on_state(k * MS, T0 + k * MS, Q, QD)
        assert d.action == Action.HOLD and d.reason == 'emergency stop' and not d.entered
    assert sup.hold_answered == 3 and sup.holds == 1


def test_a_released_emergency_stop_runs_again_on_the_next_valid_state_resynced():
    sup = make()
    run(sup, 0, 1)
    sup.set_estop(True, T0 + MS // 2)
    sup.on_state(MS, T0 + MS, Q, QD)
    d = sup.set_estop(False, T0 + 5 * MS)
    assert d.action == Action.NONE and d.reason == 'emergency stop released'
    assert sup.mode == Mode.HOLD                             # until a state comes
    d = sup.on_state(2 * MS, T0 + 6 * MS, Q, QD)
    assert d.action == Action.STEP and d.resumed and d.resync and sup.mode == Mode.RUN
    assert d.held_ns == 6 * MS - MS // 2 and sup.resumes == 1


def test_an_emergency_stop_while_holding_changes_the_reason_only():
    sup = make()
    run(sup, 0, 1)
    stale_hold(sup, T0 + 4 * MS)
    d = sup.set_estop(True, T0 + 5 * MS)
    assert not d.entered and d.reason == 'emergency stop' and sup.holds == 1
    assert sup.reason == 'emergency stop' and sup.estops == 1
    assert sup.set_estop(True, T0 + 6 * MS).reason == ''     # no change: nothing to say


# -- joint limits ------------------------------------------------------------------------
def test_a_joint_outside_its_limits_is_answered_with_the_hold_torque():
    sup = make()
    run(sup, 0, 2)
    d = sup.on_state(2 * MS, T0 + 2 * MS, OUTSIDE, QD)
    assert d.action == Action.HOLD and d.entered and sup.mode == Mode.HOLD
    assert d.reason == 'joint 0 at 1.5 rad outside its limits [-1, 1]'
    assert d.event['q'] == OUTSIDE and d.event['stamp_ns'] == MS


def test_back_inside_the_limits_the_law_resumes_resynced():
    sup = make()
    run(sup, 0, 1)
    sup.on_state(MS, T0 + MS, OUTSIDE, QD)
    d = sup.on_state(2 * MS, T0 + 2 * MS, Q, QD)
    assert d.action == Action.STEP and d.resumed and d.resync


# -- stamps ----------------------------------------------------------------------------------
@pytest.mark.parametrize('stamp,reason', [(4 * MS, 'duplicate'), (2 * MS, 'backwards')])
def test_a_stamp_at_or_before_the_last_answered_one_is_rejected_in_run(stamp, reason):
    sup = make()
    run(sup, 0, 5)
    d = sup.on_state(stamp, T0 + 5 * MS, Q, QD)
    assert d.action == Action.REJECT and d.reason == reason
    assert d.detail == f'stamp {stamp} ns after {4 * MS} ns'
    assert sup.unusable == 1 and sup.last_state_ns == T0 + 4 * MS    # not a valid state


def test_lockstep_a_stamp_jump_is_rejected_and_never_integrated():
    sup = make()
    run(sup, 0, 1)
    d = sup.on_state(4 * MS, T0 + MS, Q, QD)
    assert d.action == Action.REJECT and d.reason == 'stamp_jump'
    assert sup.on_state(3 * MS, T0 + MS, Q, QD).action == Action.STEP    # 3 periods: fine


def test_realtime_a_stamp_jump_is_rejected_against_the_machines_clock():
    sup = make(lockstep=False)
    run(sup, 0, 10, lag=7 * MS)
    d = sup.on_state(60_000 * MS, T0 + 10 * MS, Q, QD)
    assert d.action == Action.REJECT and d.reason == 'stamp_jump'
    assert 'ahead of the machine' in d.detail


def test_realtime_lost_states_do_not_lock_the_controller_out():
    sup = make(lockstep=False)
    run(sup, 0, 10)
    run(sup, 50, 60)                           # 40 states lost: the wall clock saw the gap
    assert sup.mode == Mode.RUN


def test_realtime_a_stepped_machine_clock_is_reanchored_while_holding():
    sup = make(lockstep=False)
    run(sup, 0, 10)
    stale_hold(sup, T0 + 14 * MS)
    step = 3_600_000 * MS                      # the machine's clock: +1 h
    assert sup.on_state(step + 15 * MS, T0 + 15 * MS, Q, QD).reason == 'stamp_jump'
    d = sup.on_state(step + 16 * MS, T0 + 16 * MS, Q, QD)    # two agreeing, holding
    assert d.action == Action.STEP and d.resumed and d.resync
    assert sup.on_state(step + 17 * MS, T0 + 17 * MS, Q, QD).action == Action.STEP


def test_realtime_a_stepped_machine_clock_is_not_reanchored_while_running():
    sup = make(lockstep=False, stale=100)
    run(sup, 0, 10)
    step = 3_600_000 * MS
    for k in range(10, 20):
        assert sup.on_state(step + k * MS, T0 + k * MS, Q, QD).reason == 'stamp_jump'


# -- leaving HOLD ------------------------------------------------------------------------
def test_leaving_hold_resyncs_with_the_time_held():
    sup = make(lockstep=False)
    run(sup, 0, 1)
    stale_hold(sup, T0 + 25 * MS)
    d = sup.on_state(30 * MS, T0 + 30 * MS, Q, QD)
    assert d.action == Action.STEP and d.resumed and d.resync and not d.restart
    assert d.held_ns == 5 * MS and d.event['held_s'] == 0.005 and d.event['resynced']


def test_lockstep_the_direct_successor_after_an_unanswered_hold_continues_without_resync():
    sup = make()
    run(sup, 0, 5)
    stale_hold(sup, T0 + 60 * MS)              # the plant stalled in wall time
    sup.check(T0 + 61 * MS)                    # HOLD output: the lockstep plant ignores it
    d = sup.on_state(5 * MS, T0 + 62 * MS, Q, QD)
    assert d.action == Action.STEP and d.resumed and not d.resync
    assert not d.event['resynced'] and sup.resumes == 1


def test_lockstep_a_hold_with_answered_states_resyncs():
    sup = make()
    run(sup, 0, 5)
    sup.set_estop(True, T0 + 5 * MS)
    sup.on_state(5 * MS, T0 + 5 * MS, Q, QD)          # answered with the hold torque
    sup.set_estop(False, T0 + 6 * MS)
    assert sup.on_state(6 * MS, T0 + 6 * MS, Q, QD).resync


def test_lockstep_a_state_that_is_no_direct_successor_resyncs():
    sup = make()
    run(sup, 0, 5)
    stale_hold(sup, T0 + 60 * MS)
    assert sup.on_state(7 * MS, T0 + 62 * MS, Q, QD).resync


def test_a_restarted_plant_is_accepted_in_hold_and_resynced():
    sup = make()
    run(sup, 0, 50)
    stale_hold(sup, T0 + 100 * MS)
    d = sup.on_state(0, T0 + 2000 * MS, Q, QD)        # a new plant: its stamps from 0
    assert d.action == Action.STEP and d.restart and d.resync and d.resumed
    assert sup.restarts == 1 and d.event['restart']
    run(sup, 1, 5, lag=2000 * MS - 0)                  # its successors: the law steps
    assert sup.on_state(2 * MS, T0 + 2006 * MS, Q, QD).reason == 'backwards'


# -- parameters and state ------------------------------------------------------------------
def test_configure_changes_the_deadline_and_the_limits_keeping_the_mode():
    sup = make()
    run(sup, 0, 1)
    sup.set_estop(True, T0)
    sup.configure(10, (-2.0, -3.0, -3.0), (2.0, 0.0, 0.0))
    assert sup.mode == Mode.HOLD and sup.timeout_ns == 10 * MS
    assert sup.gate.max_step_ns == 10 * MS and sup.limit_violation(OUTSIDE) is None


def test_reset_gives_a_new_supervisor():
    sup = make()
    run(sup, 0, 3)
    sup.set_estop(True, T0 + 3 * MS)
    sup.reset()
    fresh = Supervisor(MS, 3, *LIMITS, lockstep=True, lockstep_min=0.0, realtime_min=0.0)
    assert {k: v for k, v in vars(sup).items() if k != 'gate'} == \
        {k: v for k, v in vars(fresh).items() if k != 'gate'}
    assert vars(sup.gate) == vars(fresh.gate)


def test_the_longest_wait_between_two_valid_states_is_recorded():
    sup = make(stale=100)
    run(sup, 0, 3)
    sup.on_state(3 * MS, T0 + 9 * MS, Q, QD)
    assert sup.state_gap_max_ns == 7 * MS


# -- stamps: the pure checks and the gate ------------------------------------------------
@pytest.mark.parametrize('sec,nanosec,problem', [
    (0, 0, None), (1, 999_999_999, None), (-1, 0, 'negative stamp'),
    (5, 1_000_000_000, 'nanosec = 1000000000 is not below 1e9'),
    (5, 4294967295, 'nanosec = 4294967295')])
def test_a_stamp_that_is_no_ros_time_has_a_problem(sec, nanosec, problem):
    got = stamp_problem(sec, nanosec)
    assert got is None if problem is None else problem in got


def test_a_step_beyond_the_limit_has_a_problem():
    assert step_problem(3 * MS, None, 3 * MS) is None
    assert step_problem(3 * MS, 0, 3 * MS) is None
    assert 'after the last accepted state (at most 0.003 s)' in step_problem(3 * MS + 1, 0,
                                                                             3 * MS)


def test_stamp_gate_lockstep_bounds_the_step_after_the_last_accepted_state():
    gate = StampGate(3 * MS, realtime=False)
    gate.accept(0, 123)
    assert gate.check(3 * MS, 0, False) is None
    assert 'at most 0.003 s' in gate.check(60_000 * MS, 0, False)
    assert gate.check(1 * MS, 10**12, False) is None        # wall time does not matter


def test_stamp_gate_realtime_lost_states_pass_future_stamps_never():
    """States every 2 ms in the machine's clock (offset 5000 s from ours), delivered with
    0-4 ms of latency; 20 states lost on the way; then one from 60 s ahead, repeatedly."""
    gate = StampGate(6 * MS, realtime=True)
    off = 5_000_000 * MS
    for k in range(100):
        if 40 <= k < 60:
            continue                                         # lost: a 42 ms gap in stamps
        t = off + 2 * k * MS
        arrival = 2 * k * MS + (k * 7 % 5) * MS
        assert gate.check(t, arrival, False) is None, k
        gate.accept(t, arrival)
    for i in range(50):                                      # never, however often
        why = gate.check(off + 60_000 * MS, 200 * MS + i, False)
        assert why and 'ahead of the machine' in why
        assert gate.check(off + 200 * MS + 2 * i * MS, 200 * MS + 2 * i * MS, False) is None


def test_stamp_gate_realtime_reanchors_a_stepped_clock_while_holding():
    gate = StampGate(6 * MS, realtime=True)
    gate.accept(0, 0)
    step = 3_600_000 * MS                                    # the machine's clock: +1 h
    assert gate.check(step + 2 * MS, 2 * MS, True)           # one alone is refused
    assert gate.check(step + 4 * MS, 4 * MS, False)          # not while running
    assert gate.check(step + 6 * MS, 6 * MS, True) is None   # consistent, holding
    gate.accept(step + 6 * MS, 6 * MS)
    assert gate.check(step + 8 * MS, 8 * MS, False) is None
    assert gate.check(step + 8 * MS + 60_000 * MS, 10 * MS, False)


def test_stamp_gate_lockstep_reanchors_after_a_stray_old_state_while_holding():
    """One old valid state in HOLD is taken for a restarted plant; the plant's next states
    (the same state published again, then its successors) re-anchor the gate."""
    gate = StampGate(3 * MS, realtime=False)
    gate.accept(4_420 * MS, 0)
    gate.accept(100 * MS, 0, restart=True)                  # the stray old state
    assert gate.check(4_421 * MS, 0, True)                  # the plant's: refused once
    assert gate.check(4_421 * MS, 0, False)                 # running: never re-anchored
    assert gate.check(4_421 * MS, 0, True) is None          # again, agreeing, holding
    gate.accept(4_421 * MS, 0)
    assert gate.check(4_422 * MS, 0, False) is None


# -- the tracking guard --------------------------------------------------------------------
GUARD = GuardParams(error_max=(0.1, 0.1, 0.1), velocity_factor=2.0, periods=5, hold_s=0.01)
VMAX = (1.0, 1.0, 2.0)
FAR = (0.2, 0.0, 0.0)                           # a tracking error beyond error_max


def guarded(lockstep: bool = True) -> Supervisor:
    sup = Supervisor(MS, 3, *LIMITS, lockstep=lockstep, lockstep_min=0.0, realtime_min=0.0,
                     guard=GUARD, velocity_max=VMAX)
    sup.activate()
    return sup


def step(sup: Supervisor, k: int, e=(0.0, 0.0, 0.0), qd=QD):
    """State k (stamped k ms, arriving at T0 + k ms): the decision, then the guard's."""
    d = sup.on_state(k * MS, T0 + k * MS, Q, qd)
    return d, (sup.track(k * MS, T0 + k * MS, e, qd) if d.action == Action.STEP else None)


def test_the_guard_holds_after_periods_beyond_error_max():
    sup = guarded()
    for k in range(4):
        assert step(sup, k, FAR)[1].action == Action.NONE
    _, g = step(sup, 4, (0.2, -0.2, 0.0))         # joint 1: its own count, 1 period
    assert g.action == Action.HOLD and g.entered and sup.mode == Mode.HOLD
    assert g.reason == ('tracking guard: joint 0 tracking error 0.2 rad beyond 0.1 rad for 5 '
                        'periods') and sup.guard_holds == 1 and g.event['stamp_ns'] == 4 * MS


def test_the_guard_counts_consecutive_periods_only():
    sup = guarded()
    for k in range(20):
        assert step(sup, k, FAR if k % 5 else (0.0, 0.0, 0.0))[1].action == Action.NONE


def test_the_guard_holds_when_a_joint_runs_beyond_velocity_factor_times_velocity_max():
    sup = guarded()
    fast = (0.0, 0.0, 4.01)                        # bucket: 2 x 2 rad/s
    for k in range(4):
        assert step(sup, k, qd=fast)[1].action == Action.NONE
    assert step(sup, 4, qd=(0.0, 0.0, 4.0))[1].action == Action.NONE     # at the bound: in
    for k in range(5, 9):
        assert step(sup, k, qd=fast)[1].action == Action.NONE
    _, g = step(sup, 9, qd=fast)
    assert g.entered and g.reason == ('tracking guard: joint 2 at 4.01 rad/s, beyond 2 x '
                                      'velocity_max = 4 rad/s for 5 periods')


def test_a_guard_hold_lasts_hold_s_of_the_machines_time_then_resumes_resynced():
    sup = guarded()
    for k in range(5):
        step(sup, k, FAR)                          # tripped at state 4 (stamp 4 ms)
    assert sup.mode == Mode.HOLD
    for k in range(5, 14):                         # until 4 ms + hold_s = 14 ms
        d, _ = step(sup, k)
        assert d.action == Action.HOLD and d.reason.startswith('tracking guard') and \
            not d.entered
    d, g = step(sup, 14)
    assert d.action == Action.STEP and d.resumed and d.resync and g.action == Action.NONE


def test_the_guards_max_holds_th_hold_lasts_until_the_next_activation():
    """The second guard HOLD since activation (``max_holds`` 2) does not end after hold_s:
    the law lost the arm again; activating again ends it."""
    sup = guarded()
    for k in range(5):
        step(sup, k, FAR)                          # tripped at state 4
    for k in range(5, 14):
        step(sup, k)
    d, _ = step(sup, 14)                           # resumed (as above)
    assert d.resumed and sup.guard_trips == 1
    for k in range(15, 19):
        step(sup, k, FAR)
    _, g = step(sup, 19, FAR)                      # the second trip
    assert g.entered and sup.guard_trips == 2
    assert g.reason.endswith('; held until deactivated (guard HOLD 2 since activation)')
    for k in range(20, 200):                       # far beyond hold_s
        d, _ = step(sup, k)
        assert d.action == Action.HOLD and d.reason == g.reason
    sup.activate()
    d, _ = step(sup, 200)
    assert d.action == Action.STEP and sup.guard_trips == 0


def test_a_restarted_plant_ends_the_guards_hold():
    sup = guarded()
    for k in range(50, 55):
        step(sup, k, FAR)
    d, _ = step(sup, 0)
    assert d.action == Action.STEP and d.restart and d.resync


def test_a_disabled_guard_never_holds():
    sup = Supervisor(MS, 3, *LIMITS, lockstep=True, lockstep_min=0.0,
                     guard=GuardParams(enabled=False), velocity_max=VMAX)
    sup.activate()
    for k in range(50):
        assert step(sup, k, (1.9, 1.9, 1.9), (9.0, 9.0, 9.0))[1].action == Action.NONE


@pytest.mark.parametrize('key,value,match', [
    ('error_max', [0.0, 0.1, 0.1], 'guard.error_max\\[0\\]: must be > 0.0'),
    ('error_max', [0.1, 0.1, 3.0], 'guard.error_max\\[2\\]: must be <= 2.0'),
    ('velocity_factor', 0.5, 'guard.velocity_factor: must be >= 1.0'),
    ('periods', 0, 'guard.periods: must be >= 1'),
    ('hold_s', 11.0, 'guard.hold_s: must be <= 10.0')])
def test_the_guards_parameters_are_bounded(key, value, match):
    with pytest.raises(ParameterError, match=match):
        load_preset('paper_smc', {f'guard.{key}': value})


@pytest.mark.parametrize('preset', ['paper_smc', 'paper_asmc', 'improved_asmc'])
@pytest.mark.parametrize('noise', [False, True])
def test_the_default_guard_never_trips_on_the_paper_runs(preset, noise):
    """The offline run's states and tracking errors, through a lockstep supervisor with the
    default guard: every state is answered by the law."""
    from excavator_control.sim.offline import run as offline_run
    over = {'plant.noise_q': 5e-4, 'plant.noise_qd': 5e-3, 'plant.noise_seed': 3} if noise \
        else {}
    cfg = load_preset(preset, over)
    log, _ = offline_run(cfg, kernel='auto')
    sup = Supervisor(MS, 3, cfg.controller.position_min, cfg.controller.position_max,
                     lockstep=True, guard=cfg.guard, velocity_max=cfg.controller.velocity_max)
    sup.activate()
    e = log.q - log.q_ref
    for k, t in enumerate(log.t_ns.tolist()):
        now = T0 + k * MS
        assert sup.on_state(t, now, tuple(log.q[k]), tuple(log.qd[k])).action == Action.STEP
        assert sup.track(t, now, tuple(e[k]), tuple(log.qd[k])).action == Action.NONE, k


# -- one commander per machine --------------------------------------------------------------
ROGUE = ('/rogue',)


def fresh(lockstep: bool) -> Supervisor:
    return Supervisor(MS, 3, *LIMITS, lockstep=lockstep, lockstep_min=0.0, realtime_min=0.0)


def test_realtime_another_commander_at_activation_refuses_it_naming_the_node():
    sup = fresh(lockstep=False)
    why = sup.activate(ROGUE)
    assert why == 'activation refused: another commander: /rogue' and sup.refused == why
    assert not sup.active and sup.refusals == 1
    assert sup.on_commanders(T0, ()).reason == 'no other commander'
    assert sup.activate(()) == '' and sup.active and sup.refused == ''


def test_lockstep_another_commander_at_activation_is_noted_not_refused():
    sup = fresh(lockstep=True)
    assert sup.activate(ROGUE) == '' and sup.active and sup.others == ROGUE
    run(sup, 0, 5)                                   # the law steps on: offline, bit for bit
    assert sup.mode == Mode.RUN and sup.refusals == 0


def test_realtime_another_commander_before_the_first_state_refuses_the_activation_after_all():
    sup = make(lockstep=False)
    d = sup.on_commanders(T0, ROGUE)
    assert d.action == Action.DEACTIVATE and d.reason == 'activation refused: another ' \
        'commander: /rogue' and sup.refusals == 1
    assert sup.on_commanders(T0 + MS, ROGUE).action == Action.NONE     # said once


def test_realtime_another_commander_while_running_holds_with_its_name():
    sup = make(lockstep=False)
    run(sup, 0, 3)
    d = sup.on_commanders(T0 + 3 * MS, ROGUE)
    assert d.entered and d.action == Action.HOLD_OUTPUT and d.t_ns == 3 * MS   # coasted
    assert sup.mode == Mode.HOLD and sup.reason == 'another commander: /rogue'
    assert d.event['reason'] == 'another commander: /rogue' and sup.commander_holds == 1
    for k in (3, 4):                                 # answered with the hold torque
        h = sup.on_state(k * MS, T0 + k * MS, Q, QD)
        assert h.action == Action.HOLD and h.reason == 'another commander: /rogue'
    assert sup.check(T0 + 4 * MS).action == Action.NONE    # a state answered: no output due
    assert sup.check(T0 + 6 * MS).action == Action.HOLD_OUTPUT


def test_run_again_resynced_once_no_other_commander_is_left():
    sup = make(lockstep=False)
    run(sup, 0, 3)
    sup.on_commanders(T0 + 3 * MS, ROGUE)
    assert sup.on_state(3 * MS, T0 + 3 * MS, Q, QD).action == Action.HOLD
    d = sup.on_commanders(T0 + 500 * MS, ())
    assert d.action == Action.NONE and d.reason == 'no other commander'
    assert sup.mode == Mode.HOLD                     # until the next valid state
    d = sup.on_state(4 * MS, T0 + 501 * MS, Q, QD)
    assert d.action == Action.STEP and d.resumed and d.resync and d.held_ns == 498 * MS
    assert sup.mode == Mode.RUN and sup.resumes == 1


def test_another_commander_while_holding_changes_the_reason_only():
    sup = make(lockstep=False)
    run(sup, 0, 3)
    sup.set_estop(True, T0 + 3 * MS)
    d = sup.on_commanders(T0 + 4 * MS, ('/a', '/b'))
    assert d.action == Action.NONE and not d.entered and d.reason == 'another commander: /a, /b'
    assert sup.holds == 1 and sup.commander_holds == 0
    sup.set_estop(False, T0 + 5 * MS)                # the other commanders hold on
    assert sup.on_state(3 * MS, T0 + 6 * MS, Q, QD).reason == 'another commander: /a, /b'


def test_lockstep_another_commander_while_running_holds_nothing():
    sup = make(lockstep=True)
    run(sup, 0, 3)
    d = sup.on_commanders(T0 + 3 * MS, ROGUE)
    assert d.action == Action.NONE and d.reason == 'another commander: /rogue'
    run(sup, 3, 6)
    assert sup.holds == sup.commander_holds == 0


def test_an_inactive_controller_notes_other_commanders_only():
    sup = fresh(lockstep=False)
    d = sup.on_commanders(T0, ROGUE)
    assert d.action == Action.NONE and sup.mode == Mode.WAITING and sup.others == ROGUE
    assert sup.activate(sup.others).startswith('activation refused')
