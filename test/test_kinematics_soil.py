"""Kinematics (Eq. 2-3) and the soil load of Section 5."""
from __future__ import annotations

import math
import re
from typing import Callable, Sequence

import numpy as np
import pytest

from excavator_control.core import kinematics as K
from excavator_control.core import soil as S
from excavator_control.core.params import MachineParams, SoilParams, TaskParams

P = MachineParams()
TASK = TaskParams()
PHI = K.attitude(0.0, 0.925, math.pi / 6)
LINE_X = np.linspace(7.3, 4.3, 61)


def _fd_jacobian(f: Callable[[np.ndarray], Sequence[float]], q: np.ndarray,
                 eps: float = 1e-6) -> np.ndarray:
    cols = []
    for k in range(len(q)):
        dq = np.zeros(len(q))
        dq[k] = eps
        cols.append((np.array(f(q + dq)) - np.array(f(q - dq))) / (2 * eps))
    return np.stack(cols, axis=1)


def _wrap(a: np.ndarray) -> np.ndarray:
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


# -- Eq. (2) and forward kinematics ------------------------------------------------------------
def test_attitude_paper_value() -> None:
    assert PHI == pytest.approx(0.925 + math.pi / 6 - math.pi, abs=1e-15)
    assert K.attitude(1.0, 0.925, math.pi / 6) == pytest.approx(PHI + math.pi / 4, abs=1e-15)


def test_joint_positions_by_hand() -> None:
    o2, o3, o4, k = K.joint_positions(P, (math.pi / 2, -math.pi / 2, -math.pi / 2))
    assert o2 == (0.05, 0.0)
    np.testing.assert_allclose(o3, (0.05, 5.16), atol=1e-12)
    np.testing.assert_allclose(o4, (0.05 + 2.59, 5.16), atol=1e-12)
    np.testing.assert_allclose(k, (0.05 + 2.59, 5.16 - 1.33), atol=1e-12)


# -- inverse kinematics (Eq. 3) --------------------------------------------------------------
@pytest.mark.parametrize('x', LINE_X.tolist())
def test_fk_of_ik_along_paper_line(x: float) -> None:
    q = K.inverse(P, x, -1.74, PHI)
    tx, tz = K.tip(P, q)
    assert abs(tx - x) <= 1e-9 and abs(tz + 1.74) <= 1e-9
    assert q[1] < 0.0
    assert sum(q) == pytest.approx(PHI, abs=1e-12)


def test_ik_at_random_reachable_points() -> None:
    rng = np.random.default_rng(21)
    n = 0
    for _ in range(500):
        q0 = np.array([rng.uniform(-1.5, 1.5), rng.uniform(-math.pi + 0.05, -0.05),
                       rng.uniform(-math.pi, math.pi)])
        x, z = K.tip(P, q0)
        phi = float(np.sum(q0))
        q = K.inverse(P, x, z, phi)
        assert q[1] < 0.0
        np.testing.assert_allclose(K.tip(P, q), (x, z), atol=1e-9)
        # θ3 < 0 branch is unique: the same joint angles come back (mod 2π)
        assert np.max(np.abs(_wrap(np.array(q) - q0))) <= 1e-7
        n += 1
    assert n == 500


def test_ik_returns_elbow_negative_branch_not_the_other() -> None:
    q_pos = (0.3, 0.8, -0.5)                 # θ3 > 0 pose
    x, z = K.tip(P, q_pos)
    q = K.inverse(P, x, z, sum(q_pos))
    assert q[1] == pytest.approx(-0.8, abs=1e-9)
    np.testing.assert_allclose(K.tip(P, q), (x, z), atol=1e-9)


@pytest.mark.parametrize('x, z', [
    (20.0, -1.74),                                            # too far
    (0.05 + 1.33 * math.cos(PHI), 1.33 * math.sin(PHI)),      # wrist on the boom pivot
    (1.5, -1.0),                                              # inside the inner radius 2.57
    (-9.0, 3.0), (7.0, -8.0)])
def test_ik_out_of_reach_raises(x: float, z: float) -> None:
    lo, hi = K.reach_range(P)
    assert (lo, hi) == pytest.approx((2.57, 7.75))
    point = re.escape(f'tip point ({x:.6g}, {z:.6g}) m')
    pattern = rf'{point} .*out of reach.*reachable range is \[2\.57, 7\.75\] m'
    with pytest.raises(K.UnreachableError, match=pattern):
        K.inverse(P, x, z, PHI)


def test_unreachable_is_value_error() -> None:
    with pytest.raises(ValueError, match=r'tip point \(20, -1\.74\)'):
        K.inverse(P, 20.0, -1.74, PHI)


# -- Jacobians ---------------------------------------------------------------------------------
def test_tip_of_arrays_matches_the_scalar_tip() -> None:
    rng = np.random.default_rng(5)
    q = rng.uniform(-np.pi, np.pi, (3, 40))
    x, z = K.tip(P, q, xp=np)
    want = np.array([K.tip(P, q[:, i]) for i in range(40)])
    np.testing.assert_allclose(np.stack([x, z], axis=1), want, rtol=1e-13, atol=1e-13)


def test_tip_jacobian_vs_finite_difference() -> None:
    rng = np.random.default_rng(22)
    for _ in range(100):
        q = rng.uniform(-math.pi, math.pi, 3)
        J = np.array(K.tip_jacobian(P, q))
        J_fd = _fd_jacobian(lambda x: K.tip(P, x), q)
        np.testing.assert_allclose(J, J_fd, atol=1e-7)


@pytest.mark.parametrize('x', [7.3, 6.5, 5.2, 4.3])
def test_inverse_rates_vs_finite_difference_of_ik(x: float) -> None:
    """θ̇, θ̈ of inverse_rates = d/dt, d²/dt² of IK(p0 + v t + a t²/2) by central differences."""
    v = np.array([-0.6, 0.0])
    a = np.array([-0.6, 0.0])
    p0 = np.array([x, -1.74])

    def q_at(t: float) -> np.ndarray:
        pt = p0 + v * t + 0.5 * a * t * t
        return np.array(K.inverse(P, pt[0], pt[1], PHI))

    q0 = q_at(0.0)
    qd, qdd = K.inverse_rates(P, q0, tuple(v), tuple(a))
    h = 1e-5
    qd_fd = (q_at(h) - q_at(-h)) / (2 * h)
    h2 = 1e-3
    qdd_fd = (q_at(h2) - 2 * q0 + q_at(-h2)) / h2**2
    np.testing.assert_allclose(qd, qd_fd, atol=1e-8)
    np.testing.assert_allclose(qdd, qdd_fd, atol=1e-5)
    assert sum(qd) == pytest.approx(0.0, abs=1e-12)     # constant attitude
    assert sum(qdd) == pytest.approx(0.0, abs=1e-12)


def test_inverse_rates_singular_raises() -> None:
    with pytest.raises(K.UnreachableError, match='singular pose'):
        K.inverse_rates(P, (0.2, 0.0, -0.2), (0.1, 0.0), (0.0, 0.0))


# -- soil force --------------------------------------------------------------------------------
def _paper_F_newton(t: float) -> float:
    """F(t) of Section 5, typed from the paper, kN -> N."""
    return 1000.0 * (1.2752e-2 * t**5 - 6.2159e-1 * t**4 + 7.0881 * t**3
                     - 30.5077 * t**2 + 46.3161 * t - 1.8052)


@pytest.fixture
def load() -> S.SoilLoad:
    return S.SoilLoad(P, SoilParams(), TASK)


@pytest.mark.parametrize('form', ['paper', 'jacobian', 'none'])
def test_torques_of_many_states_match_torque(form: str) -> None:
    """SoilLoad.torques (the analysis's, all states at once) = torque state by state,
    inside the dig window, at its edges and outside it."""
    load = S.SoilLoad(P, SoilParams(start_time=1.0, duration=6.0, form=form), TASK, 1.3)
    rng = np.random.default_rng(7)
    t = np.concatenate([rng.uniform(-1.0, 9.0, 60), [1.0, 7.0, 0.999, 7.001]])
    q = rng.uniform(-np.pi, np.pi, (3, len(t)))
    want = np.array([load.torque(q[:, i], t[i]) for i in range(len(t))]).T
    got = load.torques(q, t)
    np.testing.assert_allclose(got, want, rtol=1e-13, atol=1e-9)
    assert np.array_equal(got == 0.0, want == 0.0)      # zero exactly where torque() is


def test_force_by_hand(load: S.SoilLoad) -> None:
    assert load.force(0.0) == pytest.approx(-1805.2, abs=1e-9)
    # t = 1: sum of the coefficients
    assert load.force(1.0) == pytest.approx(
        1000 * (0.012752 - 0.62159 + 7.0881 - 30.5077 + 46.3161 - 1.8052), rel=1e-12)
    for t in (0.5, 2.0, 3.3, 4.75, 6.0):
        assert load.force(t) == pytest.approx(_paper_F_newton(t), rel=1e-12)


def test_force_zero_outside_dig_window() -> None:
    load = S.SoilLoad(P, SoilParams(start_time=1.0, duration=6.0), TASK)
    assert load.force(0.999) == 0.0
    assert load.force(1.0) == pytest.approx(-1805.2, abs=1e-9)
    assert load.force(3.5) == pytest.approx(_paper_F_newton(2.5), rel=1e-12)
    assert load.force(7.0) == pytest.approx(_paper_F_newton(6.0), rel=1e-12)
    assert load.force(7.001) == 0.0
    assert load.force(-5.0) == 0.0
    assert load.components(10.0) == (0.0, 0.0, 0.0)


def test_force_scale() -> None:
    load = S.SoilLoad(P, SoilParams(), TASK, scale=1.5)
    assert load.force(2.0) == pytest.approx(1.5 * _paper_F_newton(2.0), rel=1e-12)


@pytest.mark.parametrize('delta', [0.1, -0.4, 1.0])
def test_components(delta: float) -> None:
    load = S.SoilLoad(P, SoilParams(delta=delta), TASK)
    for t in (0.3, 2.0, 5.5):
        f, ft, fn = load.components(t)
        assert f == pytest.approx(_paper_F_newton(t), rel=1e-12)
        assert ft == pytest.approx(f * math.cos(delta), rel=1e-12)
        assert fn == pytest.approx(f * math.sin(delta), rel=1e-12)


def test_tip_force_direction_paper_task(load: S.SoilLoad) -> None:
    """The tip moves towards -x: the tangential force points to +x, the normal one to +z."""
    t = 3.0
    f, ft, fn = load.components(t)
    assert f > 0 and ft > 0 and fn > 0
    fx, fz = load.tip_force(t)
    assert fx == pytest.approx(ft, rel=1e-12)
    assert fz == pytest.approx(fn, rel=1e-12)


def test_tip_force_on_sloped_surface() -> None:
    """Slope k = 1, motion down-left along the surface: Ft along +(1,1)/√2, Fn along (-1,1)/√2."""
    task = TaskParams(start_x=7.0, start_z=-1.0, end_x=5.0, end_z=-3.0, slope=1.0)
    load = S.SoilLoad(P, SoilParams(), task)
    _, ft, fn = load.components(2.0)
    fx, fz = load.tip_force(2.0)
    r = 1 / math.sqrt(2)
    assert fx == pytest.approx(ft * r - fn * r, rel=1e-12)
    assert fz == pytest.approx(ft * r + fn * r, rel=1e-12)


# -- soil torques -----------------------------------------------------------------------------
def _line_states() -> list[tuple[np.ndarray, float]]:
    ts = np.linspace(0.2, 5.8, 8)
    xs = 7.3 - 3.0 * ts / 6.0
    return [(np.array(K.inverse(P, x, -1.74, PHI)), float(t)) for x, t in zip(xs, ts)]


def test_jacobian_torque_is_minus_jt_f_finite_difference(load: S.SoilLoad) -> None:
    rng = np.random.default_rng(23)
    states = _line_states() + [(rng.uniform(-2, 2, 3), float(rng.uniform(0, 6)))
                               for _ in range(20)]
    for q, t in states:
        f = np.array(load.tip_force(t))
        J_fd = _fd_jacobian(lambda x: K.tip(P, x), q)
        expected = -J_fd.T @ f
        got = np.array(S.jacobian_torque(P, q, f[0], f[1]))
        np.testing.assert_allclose(got, expected, rtol=1e-7, atol=1e-6 * np.max(np.abs(f)))
        # SoilLoad.torque in the jacobian form is the same
        jl = S.SoilLoad(P, SoilParams(form='jacobian'), TASK)
        np.testing.assert_allclose(jl.torque(q, t), got, rtol=1e-14, atol=1e-9)


def test_jacobian_torque_is_virtual_work() -> None:
    """τ_Lᵀ θ̇ = -fᵀ (J θ̇): the load torque absorbs the power the force takes from the tip."""
    rng = np.random.default_rng(24)
    for _ in range(20):
        q, qd, f = rng.uniform(-2, 2, 3), rng.normal(size=3), rng.normal(size=2) * 1e4
        tl = np.array(S.jacobian_torque(P, q, f[0], f[1]))
        assert tl @ qd == pytest.approx(-f @ (np.array(K.tip_jacobian(P, q)) @ qd), rel=1e-10)


def test_paper_torque_as_printed() -> None:
    q = (0.3, -1.1, -0.7)
    ft, fn, dg, tb = 5000.0, 700.0, math.pi / 6, 0.925
    expected = (5.16 * (ft * math.sin(0.3 - dg) + fn * math.cos(0.3 - dg)),
                2.59 * (ft * math.sin(0.3 - 1.1 - dg) + fn * math.cos(0.3 - 1.1 - dg)),
                -1.33 * (ft * math.sin(tb) + fn * math.cos(tb)))
    np.testing.assert_allclose(S.paper_torque(P, q, ft, fn, dg, tb), expected, rtol=1e-14)
    load = S.SoilLoad(P, SoilParams(form='paper'), TASK)
    _, ft3, fn3 = load.components(3.0)
    np.testing.assert_allclose(load.torque(q, 3.0),
                               S.paper_torque(P, q, ft3, fn3, TASK.theta_dg, TASK.theta_b),
                               rtol=1e-15)


def test_none_form_torque_is_zero() -> None:
    load = S.SoilLoad(P, SoilParams(form='none'), TASK)
    assert load.torque((0.1, -0.6, -1.2), 3.0) == (0.0, 0.0, 0.0)


def test_paper_torque_differs_from_jacobian_torque(load: S.SoilLoad) -> None:
    """Known finding (documented in soil.py): Eq. (1)'s printed τ_L is not -Jᵀ f.

    For the same force on the paper scenario the two differ by more than 10 % on at least one
    joint at every sampled point of the dig.
    """
    for q, t in _line_states():
        _, ft, fn = load.components(t)
        fx, fz = load.tip_force(t)
        paper = np.array(S.paper_torque(P, q, ft, fn, TASK.theta_dg, TASK.theta_b))
        jac = np.array(S.jacobian_torque(P, q, fx, fz))
        rel = np.abs(paper - jac) / np.maximum(np.abs(jac), 1e-9)
        assert np.max(rel) > 0.10, (t, paper, jac)
