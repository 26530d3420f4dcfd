"""Planner (Section 3, Fig. 4, Fig. 7) and the controller-side trajectory sampler."""
from __future__ import annotations

import math
import re

import numpy as np
import pytest

from excavator_control.core import kinematics as K
from excavator_control.core import trajectory as TR
from excavator_control.core.params import JOINTS, MachineParams, ParameterError, TaskParams

P = MachineParams()
TASK = TaskParams()
PHI = K.attitude(0.0, 0.925, math.pi / 6)
L = 3.0                                   # |(7.3, -1.74) -> (4.3, -1.74)|
NS = 1_000_000_000


@pytest.fixture(scope='module')
def paper_plan() -> TR.Plan:
    return TR.plan(P, TASK)


# -- the fit (Fig. 7) --------------------------------------------------------------------------
def _own_trapezoid_distance(t: np.ndarray, T: float = 6.0, ta: float = 1.0) -> np.ndarray:
    """Distance along the line for a symmetric trapezoid, written out piecewise by hand."""
    vmax = L / (T - ta)
    return np.where(t < ta, 0.5 * vmax * t**2 / ta,
                    np.where(t <= T - ta, 0.5 * vmax * ta + vmax * (t - ta),
                             L - 0.5 * vmax * (T - t) ** 2 / ta))


def test_fit_error_below_paper_bound(paper_plan: TR.Plan) -> None:
    assert paper_plan.fit_error.shape == (3,)
    assert np.all(paper_plan.fit_error <= 0.015)
    assert np.all(paper_plan.fit_error > 1e-4)       # a real fit, not an interpolation


def test_fit_error_independent_recomputation(paper_plan: TR.Plan) -> None:
    t = np.linspace(0.0, 6.0, TASK.fit_samples)
    x = 7.3 - _own_trapezoid_distance(t)
    q = np.array([K.inverse(P, xi, -1.74, PHI) for xi in x])
    np.testing.assert_allclose(paper_plan.q_ik, q, atol=1e-12)
    err = np.empty(3)
    for j in range(3):
        c = np.polyfit(t, q[:, j], 5)              # fitted in t (the plan fits in u = t/T)
        err[j] = np.max(np.abs(np.polyval(c, t) - q[:, j]))
        np.testing.assert_allclose(paper_plan.fit(t)[:, j], np.polyval(c, t), atol=1e-9)
    np.testing.assert_allclose(paper_plan.fit_error, err, rtol=1e-6, atol=1e-10)


def test_plan_phi_and_endpoints(paper_plan: TR.Plan) -> None:
    assert paper_plan.phi == pytest.approx(PHI, abs=1e-15)
    np.testing.assert_allclose(K.tip(P, paper_plan.q_ik[0]), (7.3, -1.74), atol=1e-9)
    np.testing.assert_allclose(K.tip(P, paper_plan.q_ik[-1]), (4.3, -1.74), atol=1e-9)


def test_fit_derivatives_consistent(paper_plan: TR.Plan) -> None:
    t = np.linspace(0.1, 5.9, 30)
    h = 1e-5
    np.testing.assert_allclose(paper_plan.fit(t, 1),
                               (paper_plan.fit(t + h) - paper_plan.fit(t - h)) / (2 * h),
                               atol=1e-8)
    np.testing.assert_allclose(paper_plan.fit(t, 2),
                               (paper_plan.fit(t + h, 1) - paper_plan.fit(t - h, 1)) / (2 * h),
                               atol=1e-8)


def test_trajectory_points_are_the_fit(paper_plan: TR.Plan) -> None:
    tr = paper_plan.trajectory
    assert tr.joint_names == JOINTS
    assert len(tr.times_ns) == 601 and tr.times_ns[0] == 0 and tr.times_ns[-1] == 6 * NS
    tp = np.array(tr.times_ns) / NS
    np.testing.assert_allclose(tr.positions, paper_plan.fit(tp), atol=1e-15)
    np.testing.assert_allclose(tr.velocities, paper_plan.fit(tp, 1), atol=1e-15)
    np.testing.assert_allclose(tr.accelerations, paper_plan.fit(tp, 2), atol=1e-15)


def test_reference_ik_sends_exact_ik_path() -> None:
    task = TASK.replace(reference='ik')
    pl = TR.plan(P, task)
    tp = np.array(pl.trajectory.times_ns) / NS
    for i in (0, 150, 333, 600):
        x = 7.3 - float(_own_trapezoid_distance(np.array(tp[i])))
        np.testing.assert_allclose(pl.trajectory.positions[i], K.inverse(P, x, -1.74, PHI),
                                   atol=1e-12)


def test_unreachable_task_names_the_point() -> None:
    with pytest.raises(K.UnreachableError,
                       match=r'task point \d+ at t = [0-9.]+ s: tip point \([0-9.]+, -1\.74\) m'
                             r'.*out of reach.*reachable range'):
        TR.plan(P, TASK.replace(end_x=20.0))


def test_duration_not_multiple_of_point_period() -> None:
    with pytest.raises(ParameterError, match='not a multiple of point_period'):
        TR.plan(P, TASK.replace(duration=6.005))


# -- speed profiles (Fig. 4) ------------------------------------------------------------------
def test_trapezoid_profile() -> None:
    T = TASK.duration
    t = np.linspace(0.0, T, 60001)
    s, v, a = TR.profile(TASK, t)
    vmax = L / (T - 1.0)
    assert vmax == pytest.approx(0.6)
    assert s[0] == 0.0 and s[-1] == pytest.approx(L, abs=1e-12)
    assert np.max(v) == pytest.approx(vmax, rel=1e-12)
    np.testing.assert_allclose(s, _own_trapezoid_distance(t), atol=1e-12)
    # speed continuous, no jumps bigger than a·dt
    assert np.max(np.abs(np.diff(v))) <= vmax * (t[1] - t[0]) * 1.0001
    # 1 s acceleration, cruise, 1 s deceleration
    assert np.all(a[t < 1.0] == pytest.approx(vmax))
    assert np.all(a[(t > 1.0) & (t < 5.0)] == 0.0)
    assert np.all(a[t > 5.0] == pytest.approx(-vmax))
    assert v[0] == 0.0 and v[-1] == 0.0
    # distance is the integral of the speed
    s_int = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * np.diff(t))])
    np.testing.assert_allclose(s, s_int, atol=1e-8)


def test_trapezoid_profile_asymmetric() -> None:
    task = TASK.replace(accel_time=2.0, decel_time=0.5)
    s, v, _ = TR.profile(task, np.array([0.0, 2.0, 5.5, 6.0]))
    vmax = L / (6.0 - 1.0 - 0.25)
    np.testing.assert_allclose(v, [0.0, vmax, vmax, 0.0], atol=1e-12)
    np.testing.assert_allclose(s, [0.0, vmax, L - 0.25 * vmax, L], atol=1e-12)


def test_quintic_profile() -> None:
    task = TASK.replace(profile='quintic')
    t = np.linspace(0.0, 6.0, 6001)
    s, v, a = TR.profile(task, t)
    assert s[0] == 0.0 and s[-1] == pytest.approx(L, abs=1e-12)
    assert v[0] == 0.0 and v[-1] == pytest.approx(0.0, abs=1e-12)
    assert a[0] == 0.0 and a[-1] == pytest.approx(0.0, abs=1e-12)
    assert np.max(v) == pytest.approx(L / 6.0 * 1.875, rel=1e-6)        # 15/8 L/T at T/2
    np.testing.assert_allclose(np.gradient(s, t)[1:-1], v[1:-1], atol=1e-6)
    assert np.all(TR.plan(P, task).fit_error <= 0.015)


def test_profile_clamps_outside_duration() -> None:
    s, v, a = TR.profile(TASK, np.array([-1.0, 7.0]))
    np.testing.assert_allclose(s, [0.0, L], atol=1e-12)
    np.testing.assert_allclose(v, [0.0, 0.0], atol=1e-12)


# -- quintic Hermite ---------------------------------------------------------------------------
@pytest.mark.parametrize('h', [0.01, 0.5, 2.0])
def test_hermite5_reproduces_quintic(h: float) -> None:
    rng = np.random.default_rng(int(h * 1000))
    for _ in range(20):
        c = rng.uniform(-1.0, 1.0, (3, 6))            # P_j(t) = Σ c_jk (t/h)^k
        polys = [np.polynomial.Polynomial(cj * h ** -np.arange(6.0)) for cj in c]

        def ev(t: float, d: int) -> np.ndarray:
            return np.array([(pj.deriv(d) if d else pj)(t) for pj in polys])

        ends = [tuple(ev(0.0, d)) for d in range(3)] + [tuple(ev(h, d)) for d in range(3)]
        for u in np.linspace(0.0, 1.0, 13):
            got = TR.hermite5(*ends, h, float(u))
            for d in range(3):
                scale = np.max(np.abs(c)) / h**d
                np.testing.assert_allclose(got[d], ev(u * h, d), rtol=0, atol=1e-12 * scale)


def test_hermite5_not_exact_for_sixth_order() -> None:
    """The exactness above is meaningful: a t⁶ term is not reproduced."""
    h = 1.0
    p0, v0, a0 = (0.0,), (0.0,), (0.0,)
    p1, v1, a1 = (1.0,), (6.0,), (30.0,)
    pos, _, _ = TR.hermite5(p0, v0, a0, p1, v1, a1, h, 0.5)
    assert abs(pos[0] - 0.5**6) > 1e-3


# -- sampler -----------------------------------------------------------------------------------
@pytest.fixture(scope='module')
def late_plan() -> TR.Plan:
    return TR.plan(P, TASK.replace(start_time=0.25))


def test_sampler_at_point_times(late_plan: TR.Plan) -> None:
    tr = late_plan.trajectory
    assert tr.start_ns == 250_000_000
    smp = TR.TrajectorySampler(tr)
    assert smp.end_ns == 250_000_000 + 6 * NS
    for i in list(range(0, 601, 37)) + [600]:
        pos, vel, acc = smp.sample(tr.start_ns + tr.times_ns[i])
        np.testing.assert_array_equal(pos, tr.positions[i])
        np.testing.assert_allclose(vel, tr.velocities[i], rtol=1e-14, atol=1e-15)
        np.testing.assert_allclose(acc, tr.accelerations[i], rtol=1e-13, atol=1e-15)


def test_sampler_between_points_is_the_fit(late_plan: TR.Plan) -> None:
    smp = TR.TrajectorySampler(late_plan.trajectory)
    rng = np.random.default_rng(31)
    stamps = np.sort(rng.integers(250_000_001, 250_000_000 + 6 * NS, 400))
    # also in reverse order (the sampler caches the last interval)
    for t_ns in list(stamps) + list(stamps[::-1][:50]):
        t = (int(t_ns) - 250_000_000) / NS
        pos, vel, acc = smp.sample(int(t_ns))
        np.testing.assert_allclose(pos, late_plan.fit(np.array([t]))[0], rtol=0, atol=1e-10)
        np.testing.assert_allclose(vel, late_plan.fit(np.array([t]), 1)[0], rtol=0, atol=1e-10)
        # θ̈: rounding of the point values (|θ| ~ 2 rad, ε ~ 2e-16) is amplified by 1/h² = 1e4
        # in the Hermite coefficients; measured max 3e-10 rad/s² (|θ̈| <= 0.61), so 1e-9 here.
        np.testing.assert_allclose(acc, late_plan.fit(np.array([t]), 2)[0], rtol=0, atol=1e-9)


def test_sampler_before_start_and_after_end(late_plan: TR.Plan) -> None:
    tr = late_plan.trajectory
    smp = TR.TrajectorySampler(tr)
    for t_ns in (0, 100, 249_999_999):
        pos, vel, acc = smp.sample(t_ns)
        np.testing.assert_array_equal(pos, tr.positions[0])
        assert vel == (0.0, 0.0, 0.0) and acc == (0.0, 0.0, 0.0)
    assert np.any(tr.velocities[0] != 0.0)             # at the start itself: the point's values
    for t_ns in (smp.end_ns + 1, smp.end_ns + 10 * NS):
        pos, vel, acc = smp.sample(t_ns)
        np.testing.assert_array_equal(pos, tr.positions[-1])
        assert vel == (0.0, 0.0, 0.0) and acc == (0.0, 0.0, 0.0)


# -- JointTrajectoryData -------------------------------------------------------------------
def _data(n: int = 4, names: tuple[str, ...] = JOINTS, **kw) -> TR.JointTrajectoryData:
    rng = np.random.default_rng(n)
    args = dict(joint_names=names, start_ns=0, times_ns=tuple(range(0, n * 10, 10)),
                positions=rng.normal(size=(n, len(names))),
                velocities=rng.normal(size=(n, len(names))),
                accelerations=rng.normal(size=(n, len(names))))
    args.update(kw)
    return TR.JointTrajectoryData(**args)


def test_reorder_maps_by_name() -> None:
    d = _data()
    perm = (2, 0, 1)
    shuffled = TR.JointTrajectoryData(tuple(JOINTS[i] for i in perm), 5, d.times_ns,
                                      d.positions[:, perm], d.velocities[:, perm],
                                      d.accelerations[:, perm])
    back = shuffled.reorder(JOINTS)
    assert back.joint_names == JOINTS and back.start_ns == 5
    np.testing.assert_array_equal(back.positions, d.positions)
    np.testing.assert_array_equal(back.velocities, d.velocities)
    np.testing.assert_array_equal(back.accelerations, d.accelerations)
    assert d.reorder(JOINTS) is d


@pytest.mark.parametrize('joints', [('boom_joint', 'stick_joint', 'arm_joint'),
                                    ('boom_joint', 'stick_joint'),
                                    ('boom_joint', 'stick_joint', 'bucket_joint', 'x')])
def test_reorder_rejects_unknown_or_missing_names(joints: tuple[str, ...]) -> None:
    with pytest.raises(ValueError, match=r'trajectory joints .* do not match .*missing'):
        _data().reorder(joints)


def test_reorder_rejects_duplicate_names() -> None:
    d = _data(names=('boom_joint', 'boom_joint', 'bucket_joint'))
    with pytest.raises(ValueError, match='do not match'):
        d.reorder(('boom_joint', 'bucket_joint', 'boom_joint'))


@pytest.mark.parametrize('field', ['positions', 'velocities', 'accelerations'])
@pytest.mark.parametrize('bad', [math.nan, math.inf, -math.inf])
def test_data_rejects_non_finite(field: str, bad: float) -> None:
    arr = np.zeros((4, 3))
    arr[2, 1] = bad
    with pytest.raises(ValueError, match=rf'trajectory {field} contains non-finite values'):
        _data(**{field: arr})


@pytest.mark.parametrize('field', ['positions', 'velocities', 'accelerations'])
@pytest.mark.parametrize('shape', [(3, 3), (4, 2), (4,), (4, 3, 1)])
def test_data_rejects_wrong_shape(field: str, shape: tuple[int, ...]) -> None:
    with pytest.raises(ValueError, match=re.escape(f'trajectory {field} has shape {shape}, '
                                                   'expected (4, 3)')):
        _data(**{field: np.zeros(shape)})


@pytest.mark.parametrize('times', [(0, 10, 10, 20), (0, 20, 10, 30), (30, 20, 10, 0)])
def test_data_rejects_non_increasing_times(times: tuple[int, ...]) -> None:
    with pytest.raises(ValueError, match='not strictly increasing'):
        _data(times_ns=times)


def test_data_rejects_negative_and_empty() -> None:
    with pytest.raises(ValueError, match='must not be negative'):
        _data(times_ns=(-10, 0, 10, 20))
    with pytest.raises(ValueError, match='no points'):
        _data(times_ns=(), positions=np.zeros((0, 3)), velocities=np.zeros((0, 3)),
              accelerations=np.zeros((0, 3)))


def test_data_rejects_too_many_points() -> None:
    n = TR.JointTrajectoryData.MAX_POINTS + 1
    z = np.zeros((n, 3))
    with pytest.raises(ValueError, match=rf'{n} points, more than the limit 100000'):
        TR.JointTrajectoryData(JOINTS, 0, tuple(range(n)), z, z, z)
    ok = TR.JointTrajectoryData(JOINTS, 0, tuple(range(n - 1)), z[1:], z[1:], z[1:])
    assert len(ok.times_ns) == n - 1
