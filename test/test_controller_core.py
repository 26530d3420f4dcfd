"""ControllerCore (pure, synthetic time): plans checked and replaced from their stamp, the
realtime time base (a plan stamped 0 starts at activation, the soil schedule with it), the
re-synchronisation on leaving HOLD and the hold outputs."""
from __future__ import annotations

import math

import numpy as np
import pytest

from excavator_control.core.controller import build_controller, build_plan
from excavator_control.core.params import ParameterError, load_preset
from excavator_control.core.trajectory import JointTrajectoryData

MS = 1_000_000


def _core(preset: str = 'paper_smc'):
    cfg = load_preset(preset)
    core = build_controller(cfg.machine, cfg.soil, cfg.planner, cfg.controller)
    return cfg, core, build_plan(cfg).trajectory


def _two_points(q0, q1, start_ns=0, dt_s=2.0, v=(0.0, 0.0, 0.0), a=(0.0, 0.0, 0.0)):
    joints = ('boom_joint', 'stick_joint', 'bucket_joint')
    return JointTrajectoryData(joints, start_ns, (0, int(dt_s * 1e9)), np.array([q0, q1]),
                               np.array([v, v]), np.array([a, a]))


@pytest.mark.parametrize('field,value,match', [
    ('positions', 100.0, 'boom_joint position 100 rad outside'),
    ('velocities', 3.0, 'boom_joint velocity 3 rad/s outside'),
    ('accelerations', -50.0, 'boom_joint acceleration -50 rad/s\\^2 outside'),
])
def test_a_plan_beyond_the_limits_is_refused(field, value, match):
    _, core, traj = _core()
    arr = getattr(traj, field).copy()
    arr[5, 0] = value
    bad = JointTrajectoryData(traj.joint_names, traj.start_ns, traj.times_ns,
                              *(arr if f == field else getattr(traj, f)
                                for f in ('positions', 'velocities', 'accelerations')))
    with pytest.raises(ValueError, match=f'trajectory point 5: {match}'):
        core.set_trajectory(bad)
    assert core.sampler is None


def test_a_plan_replaces_the_old_one_from_its_stamp_with_a_continuous_reference():
    _, core, traj = _core()
    core.set_trajectory(traj)
    q, qd = (0.14, -0.6, -1.23), (0.0, 0.0, 0.0)
    for k in range(101):
        core.step(k * 10 * MS, q, qd)                       # up to t = 1 s
    new = _two_points((0.2, -1.0, -1.0), (0.25, -1.1, -0.9), start_ns=3000 * MS)
    core.set_trajectory(new, now_ns=1000 * MS)
    assert core.pending is not None
    old = core.sampler
    for k in range(101, 600):
        t = k * 10 * MS
        _, ref = core.step(t, q, qd)
        if t < 3000 * MS:                                    # the old plan until its start
            assert core.pending is not None and ref == old.sample(t)
        if t == 3000 * MS:                                   # the switch: no jump
            assert core.pending is None and core.sampler.traj.start_ns == 3000 * MS
            p, v, _ = old.sample(t)
            assert ref[0] == p and ref[1] == v
    np.testing.assert_allclose(ref[0], new.positions[1], atol=1e-12)   # the new plan's end


def test_a_plan_stamped_zero_while_running_starts_now_and_one_in_the_past_is_refused():
    _, core, traj = _core()
    core.set_trajectory(traj)
    core.step(0, (0.1, -0.6, -1.2), (0.0, 0.0, 0.0))
    core.set_trajectory(_two_points((0.2, -1.0, -1.0), (0.2, -1.0, -1.0)), now_ns=500 * MS)
    assert core.pending.traj.start_ns == 500 * MS
    with pytest.raises(ValueError, match='starts at 0.1 s, before the last state'):
        core.set_trajectory(_two_points((0.2, -1.0, -1.0), (0.2, -1.0, -1.0),
                                        start_ns=100 * MS), now_ns=500 * MS)


@pytest.mark.parametrize('preset', ['paper_smc', 'paper_asmc', 'improved_asmc'])
def test_the_plan_and_the_soil_schedule_start_at_activation(preset):
    """Two controllers see the same states, one in a clock that reads 1234.5 s more: started
    on their first state, they command the same torques (a plan stamped 0 and the nominal
    soil torque both count from the start)."""
    _, a, traj = _core(preset)
    _, b, _ = _core(preset)
    a.set_trajectory(traj)
    b.set_trajectory(traj)
    off = 1_234_500 * MS
    rng = np.random.default_rng(3)
    q, qd = np.array([0.1, -0.6, -1.2]), np.zeros(3)
    a.start(0, q, qd, 0.5)
    b.start(off, q, qd, 0.5)
    assert b.epoch_ns == off and b.sampler.traj.start_ns == off
    for k in range(0, 6000, 7):
        q = q + rng.normal(scale=1e-3, size=3)
        qd = rng.normal(scale=1e-2, size=3)
        out_a, ref_a = a.step(k * MS, tuple(q), tuple(qd))
        out_b, ref_b = b.step(off + k * MS, tuple(q), tuple(qd))
        np.testing.assert_allclose(out_b.tau, out_a.tau, rtol=1e-9, atol=1e-6)
        np.testing.assert_allclose(ref_b[0], ref_a[0], rtol=0, atol=1e-12)


def test_start_begins_at_the_measured_state_and_blends_into_the_plan():
    _, core, traj = _core()
    core.set_trajectory(traj)
    q, qd = (0.3, -0.9, -0.8), (0.05, 0.0, -0.1)            # far from the plan's start
    core.start(7 * 10**9, q, qd, 0.5)
    out, ref = core.step(7 * 10**9, q, qd)
    assert ref[0] == q and ref[1] == qd and out.s == (0.0, 0.0, 0.0)
    p0 = core.sampler.sample(7 * 10**9)[0]
    dur = max(0.5, core.blend_time([a - b for a, b in zip(q, p0)]))
    assert dur > 0.5                                         # this far: longer than 0.5 s
    t_end = 7 * 10**9 + int(dur * 1e9) + 1
    _, ref = core.step(t_end, q, qd)                         # after the blend: the plan
    np.testing.assert_array_equal(ref[0], core.sampler.sample(t_end)[0])


@pytest.mark.parametrize('held,period,want', [(0.006, 0.002, 0.04), (0.05, 0.002, 0.25),
                                              (0.1, 0.001, 0.5), (3.0, 0.01, 0.5),
                                              (0.0, 0.01, 0.2)])
def test_the_resume_blend_grows_with_the_hold(held, period, want):
    _, core, _ = _core()
    assert core.resume_blend(held, period) == pytest.approx(want)


def test_a_late_start_far_from_the_plan_blends_within_the_speed_limits():
    """The controller starts 2.7 s into the plan with the arm still at the initial pose:
    the reference reaches the plan at no more than half of velocity_max / acceleration_max
    above the plan's own rates (checked on the sampled reference)."""
    cfg, core, traj = _core()
    core.set_trajectory(traj)
    q0, t0 = (0.1, -0.6, -1.2), 2_700 * MS
    core.start(t0, q0, (0.0, 0.0, 0.0), cfg.controller.start_blend)
    vmax = np.array(cfg.controller.velocity_max)
    plan_v = np.abs(traj.velocities).max(axis=0)
    refs = [core.step(t0 + k * MS, q0, (0.0, 0.0, 0.0))[1] for k in range(0, 6000, 2)]
    v = np.abs(np.array([r[1] for r in refs])).max(axis=0)
    assert np.all(v <= plan_v + 0.5 * vmax + 1e-9), (v, plan_v)
    assert core._blend is None                          # on the plan by the end


def test_a_plan_whose_start_has_passed_starts_at_the_first_activation_only():
    _, core, traj = _core()
    core.set_trajectory(traj.shifted(1_000 * MS))          # an absolute start at 1 s
    q = tuple(traj.positions[0])
    assert core.start(2_700 * MS, q, (0.0, 0.0, 0.0), 0.5) == 1_700 * MS
    assert core.sampler.traj.start_ns == 2_700 * MS and core.epoch_ns == 1_700 * MS
    assert core.start(9_000 * MS, q, (0.0, 0.0, 0.0), 0.5) == 0   # re-activation: go on
    _, later, _ = _core()
    later.set_trajectory(traj.shifted(5_000 * MS))         # an operator start ahead
    assert later.start(2_700 * MS, q, (0.0, 0.0, 0.0), 0.5) == 0
    assert later.sampler.traj.start_ns == 5_000 * MS


def test_joint_limits_must_be_ordered() -> None:
    with pytest.raises(ParameterError, match='position_min must be below position_max'):
        load_preset('paper_smc', {'controller.position_min': [1.0, 0.0, 0.0],
                                  'controller.position_max': [0.0, 1.0, 1.0]})


def _asmc(**sets: object):
    cfg = load_preset('paper_asmc', {f'controller.{k}': v for k, v in sets.items()})
    core = build_controller(cfg.machine, cfg.soil, cfg.planner, cfg.controller)
    core.set_trajectory(build_plan(cfg).trajectory)
    return core


@pytest.mark.parametrize('blend', [0.5, 0.3, 0.7, 0.123])
def test_resync_zeroes_the_error_and_blends_back_onto_the_plan(blend: float) -> None:
    core = _asmc(resume_blend=blend)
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
    core = _asmc(resume_blend=blend, law=law)
    for _ in range(500):
        t0 = rnd.randrange(0, 7_000_000_000)
        p, v, _ = core.sampler.sample(t0)
        q = tuple(a + rnd.uniform(-0.2, 0.2) for a in p)
        qd = tuple(a + rnd.uniform(-0.5, 0.5) for a in v)
        core.resync(t0, q, qd)
        out, _ = core.step(t0, q, qd)
        assert out.s == (0.0, 0.0, 0.0), (t0, q, qd, out.s)


@pytest.mark.parametrize('mode', ['pose', 'gravity', 'zero', 'silent'])
def test_each_hold_output_mode_commands_its_torque(mode: str) -> None:
    core = _asmc(hold_output=mode)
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
