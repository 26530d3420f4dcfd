"""ExcavatorModel (paper Eq. 1, Section 2) against an independent sympy Lagrangian derivation.

The reference is built from first principles only: the positions of the three centres of
gravity of a planar 3-link arm with *relative* joint angles (θ2, θ3, θ4), z up, O2 at (a1, 0),
link CoG i at distance r_i from its joint at the angle (cumulative joint angle + α_i),
moments of inertia about the CoG. From T and V, Lagrange's equations

    d/dt ∂T/∂θ̇ - ∂T/∂θ + ∂V/∂θ = D(θ) θ̈ + h(θ, θ̇) + G(θ)

give D = ∂²T/∂θ̇², the Coriolis/centripetal vector h = (∂/∂θ ∂T/∂θ̇) θ̇ - ∂T/∂θ and G = ∂V/∂θ.
None of the printed expressions of the paper (or of model.py) is used.
"""
from __future__ import annotations

import dataclasses
from typing import Callable

import numpy as np
import pytest
import sympy as sp

from excavator_control.core.model import ExcavatorModel, NominalModel, model_error, solve_sym3
from excavator_control.core.params import MachineParams

N_STATES = 120
REL = 1e-9

_PARAM_NAMES = ('a1', 'a2', 'a3', 'r2', 'r3', 'r4', 'alpha2', 'alpha3', 'alpha4',
                'm_boom', 'm_stick', 'm_bucket', 'i_boom', 'i_stick', 'i_bucket', 'g')


@dataclasses.dataclass(frozen=True)
class Reference:
    """Lambdified reference terms f(q, qd, params) -> array."""

    D: Callable[..., list]
    h: Callable[..., list]
    G: Callable[..., list]
    C: Callable[..., list]          # Christoffel-symbol C(θ, θ̇)
    Ddot: Callable[..., list]       # Ḋ = Σ_k ∂D/∂θ_k θ̇_k
    V: Callable[..., float]
    T: Callable[..., float]


def _derive() -> Reference:
    q = sp.symbols('q2 q3 q4', real=True)
    v = sp.symbols('v2 v3 v4', real=True)
    par = sp.symbols(' '.join(_PARAM_NAMES), real=True)
    a1, a2, a3, r2, r3, r4, al2, al3, al4, m2, m3, m4, i2, i3, i4, g = par
    qv, vv = sp.Matrix(q), sp.Matrix(v)

    def unit(angle: sp.Expr) -> sp.Matrix:
        return sp.Matrix([sp.cos(angle), sp.sin(angle)])

    ang2, ang3, ang4 = q[0], q[0] + q[1], q[0] + q[1] + q[2]   # absolute link angles
    o2 = sp.Matrix([a1, 0])
    o3 = o2 + a2 * unit(ang2)
    o4 = o3 + a3 * unit(ang3)
    cogs = ((o2 + r2 * unit(ang2 + al2), m2, i2, ang2),
            (o3 + r3 * unit(ang3 + al3), m3, i3, ang3),
            (o4 + r4 * unit(ang4 + al4), m4, i4, ang4))
    kin = sp.Integer(0)
    pot = sp.Integer(0)
    for pos, m, inertia, ang in cogs:
        vel = pos.jacobian(qv) * vv
        omega = (sp.Matrix([ang]).jacobian(qv) * vv)[0]
        kin += sp.Rational(1, 2) * m * (vel.T * vel)[0] + sp.Rational(1, 2) * inertia * omega**2
        pot += g * m * pos[1]
    momentum = sp.Matrix([sp.diff(kin, x) for x in v])
    D = momentum.jacobian(vv)
    h = momentum.jacobian(qv) * vv - sp.Matrix([sp.diff(kin, x) for x in q])
    G = sp.Matrix([sp.diff(pot, x) for x in q])
    C = sp.zeros(3, 3)
    for k in range(3):
        for j in range(3):
            C[k, j] = sum(sp.Rational(1, 2) * (sp.diff(D[k, j], q[i]) + sp.diff(D[k, i], q[j])
                                               - sp.diff(D[i, j], q[k])) * v[i]
                          for i in range(3))
    Ddot = sp.Matrix(3, 3, lambda i, j: sum(sp.diff(D[i, j], q[k]) * v[k] for k in range(3)))
    args = (q, v, par)
    lam = lambda e: sp.lambdify(args, e, modules='numpy', cse=True)  # noqa: E731
    return Reference(lam(D), lam(h), lam(G), lam(C), lam(Ddot), lam(pot), lam(kin))


@pytest.fixture(scope='module')
def ref() -> Reference:
    return _derive()


PARAMS = {
    'paper': MachineParams(),
    'heavy': MachineParams().replace(m_boom=1566.0 * 1.3, m_stick=735.0 * 1.3,
                                     m_bucket=432.0 * 1.3),
    'perturbed': MachineParams().replace(
        a1=0.4, a2=4.7, a3=2.9, r2=2.2, r3=1.1, r4=0.8, alpha2=-0.3, alpha3=0.7,
        alpha4=-0.5, m_boom=2000.0, m_stick=600.0, m_bucket=550.0, i_boom=9000.0,
        i_stick=1000.0, i_bucket=150.0, b_boom=300.0, b_stick=120.0, b_bucket=40.0, g=9.81),
}


@pytest.fixture(params=sorted(PARAMS))
def machine(request: pytest.FixtureRequest) -> MachineParams:
    return PARAMS[request.param]


def _pvec(p: MachineParams) -> tuple[float, ...]:
    return tuple(getattr(p, n) for n in _PARAM_NAMES)


def _states(seed: int, n: int = N_STATES) -> list[tuple[np.ndarray, np.ndarray]]:
    rng = np.random.default_rng(seed)
    return [(rng.uniform(-np.pi, np.pi, 3), rng.uniform(-2.0, 2.0, 3)) for _ in range(n)]


def _close(actual: np.ndarray, expected: np.ndarray, rel: float = REL) -> None:
    """Relative agreement, scaled by the size of the reference (entries may be ~0)."""
    expected = np.asarray(expected, dtype=float)
    scale = max(float(np.max(np.abs(expected))), 1e-300)
    np.testing.assert_allclose(np.asarray(actual, dtype=float), expected, rtol=rel,
                               atol=rel * scale)


# -- D, C θ̇, G, C entries -------------------------------------------------------------------
def test_inertia_matches_lagrangian(ref: Reference, machine: MachineParams) -> None:
    m, P = ExcavatorModel(machine), _pvec(machine)
    for q, qd in _states(1):
        _close(np.array(m.inertia(q)), np.array(ref.D(q, qd, P), dtype=float))


def test_coriolis_vector_matches_lagrangian(ref: Reference, machine: MachineParams) -> None:
    m, P = ExcavatorModel(machine), _pvec(machine)
    for q, qd in _states(2):
        cv = np.array(m.coriolis(q, qd)) @ qd
        _close(cv, np.array(ref.h(q, qd, P), dtype=float).ravel())


def test_gravity_matches_lagrangian(ref: Reference, machine: MachineParams) -> None:
    m, P = ExcavatorModel(machine), _pvec(machine)
    for q, qd in _states(3):
        _close(np.array(m.gravity(q)), np.array(ref.G(q, qd, P), dtype=float).ravel())


def test_coriolis_matrix_is_christoffel(ref: Reference, machine: MachineParams) -> None:
    """The printed C itself (entry by entry) is the Christoffel-symbol C."""
    m, P = ExcavatorModel(machine), _pvec(machine)
    for q, qd in _states(4):
        _close(np.array(m.coriolis(q, qd)), np.array(ref.C(q, qd, P), dtype=float))


def test_reference_is_not_trivially_matched(ref: Reference) -> None:
    """Sanity of the comparison: a wrong parameter set must not agree with the reference."""
    p = MachineParams()
    wrong = ExcavatorModel(p.replace(alpha4=p.alpha4 + 0.01))
    q, qd = _states(5, 1)[0]
    with pytest.raises(AssertionError):
        _close(np.array(wrong.inertia(q)), np.array(ref.D(q, qd, _pvec(p)), dtype=float))
    with pytest.raises(AssertionError):
        _close(np.array(wrong.gravity(q)), np.array(ref.G(q, qd, _pvec(p)), dtype=float).ravel())


# -- structural properties ---------------------------------------------------------------------
def test_inertia_symmetric_positive_definite(machine: MachineParams) -> None:
    m = ExcavatorModel(machine)
    for q, _ in _states(6):
        D = np.array(m.inertia(q))
        assert np.array_equal(D, D.T)
        assert np.min(np.linalg.eigvalsh(D)) > 0.0


def test_ddot_minus_2c_skew_symbolic(ref: Reference, machine: MachineParams) -> None:
    m, P = ExcavatorModel(machine), _pvec(machine)
    for q, qd in _states(7):
        N = np.array(ref.Ddot(q, qd, P), dtype=float) - 2.0 * np.array(m.coriolis(q, qd))
        scale = np.max(np.abs(ref.Ddot(q, qd, P)))
        assert np.max(np.abs(N + N.T)) <= 1e-9 * scale
        s = np.random.default_rng(0).normal(size=3)
        assert abs(s @ N @ s) <= 1e-9 * scale * (s @ s)


def test_ddot_minus_2c_skew_finite_difference(machine: MachineParams) -> None:
    """Ḋ by a central difference of inertia() along θ̇ (no sympy at all)."""
    m = ExcavatorModel(machine)
    eps = 1e-6
    for q, qd in _states(8, 40):
        Ddot = (np.array(m.inertia(q + eps * qd)) - np.array(m.inertia(q - eps * qd))) / (2 * eps)
        N = Ddot - 2.0 * np.array(m.coriolis(q, qd))
        assert np.max(np.abs(N + N.T)) <= 1e-6 * max(np.max(np.abs(Ddot)), 1.0)


# -- forward / inverse / solve / energy ----------------------------------------------------------
def test_forward_inverts_inverse(machine: MachineParams) -> None:
    m = ExcavatorModel(machine)
    rng = np.random.default_rng(9)
    for q, qd in _states(9):
        acc = rng.uniform(-3.0, 3.0, 3)
        tl = rng.uniform(-2e4, 2e4, 3)
        tau = np.array(m.inverse(q, qd, qd, acc)) + tl
        _close(np.array(m.forward(q, qd, tau, tl)), acc, rel=1e-9)


def test_forward_matches_matrix_solve(machine: MachineParams) -> None:
    """The inlined forward() = D⁻¹ (τ - τ_L - C θ̇ - G - B) from the matrix methods."""
    m = ExcavatorModel(machine)
    rng = np.random.default_rng(15)
    b = np.array([machine.b_boom, machine.b_stick, machine.b_bucket])
    for q, qd in _states(15, 60):
        tau, tl = rng.uniform(-1e5, 1e5, 3), rng.uniform(-2e4, 2e4, 3)
        rhs = (tau - tl - np.array(m.coriolis(q, qd)) @ qd - np.array(m.gravity(q)) - b * qd)
        _close(np.array(m.forward(q, qd, tau, tl)), np.linalg.solve(np.array(m.inertia(q)), rhs),
               rel=1e-9)


def test_inverse_is_d_a_plus_c_w_plus_g_plus_b(machine: MachineParams) -> None:
    """inverse() with w != θ̇: D a + C(θ, θ̇) w + G + B(θ̇), from the matrix methods."""
    m = ExcavatorModel(machine)
    rng = np.random.default_rng(10)
    for q, qd in _states(10, 30):
        a, w = rng.normal(size=3), rng.normal(size=3)
        expected = (np.array(m.inertia(q)) @ a + np.array(m.coriolis(q, qd)) @ w
                    + np.array(m.gravity(q))
                    + np.array([machine.b_boom, machine.b_stick, machine.b_bucket]) * qd)
        _close(np.array(m.inverse(q, qd, w, a)), expected, rel=1e-12)


def test_solve_sym3_matches_numpy() -> None:
    rng = np.random.default_rng(11)
    for _ in range(200):
        A = rng.normal(size=(3, 3))
        D = A @ A.T + 0.1 * np.eye(3)
        r = rng.normal(size=3) * 10.0 ** rng.uniform(-3, 3)
        x = solve_sym3(D[0, 0], D[0, 1], D[0, 2], D[1, 1], D[1, 2], D[2, 2], *r)
        expected = np.linalg.solve(D, r)
        np.testing.assert_allclose(x, expected, rtol=1e-8,
                                   atol=1e-9 * np.max(np.abs(expected)))


def test_energy_matches_lagrangian(ref: Reference, machine: MachineParams) -> None:
    m, P = ExcavatorModel(machine), _pvec(machine)
    for q, qd in _states(12):
        kin, pot = m.energy(q, qd)
        v_ref, t_ref = float(ref.V(q, qd, P)), float(ref.T(q, qd, P))
        assert pot == pytest.approx(v_ref, rel=REL, abs=REL * machine.g * 3000.0)
        assert kin == pytest.approx(t_ref, rel=REL)


def test_potential_zero_at_pivot_height_when_cogs_level() -> None:
    """With all CoGs on the x axis (α = 0, θ = 0) the potential is zero (datum = O2 height)."""
    p = MachineParams().replace(alpha2=0.0, alpha3=0.0, alpha4=0.0)
    assert ExcavatorModel(p).energy((0.0, 0.0, 0.0), (0.0, 0.0, 0.0)) == (0.0, 0.0)


# -- nominal model and E ----------------------------------------------------------------------
def test_nominal_model_scales_each_term() -> None:
    p = PARAMS['perturbed']
    m = ExcavatorModel(p)
    nom = NominalModel(m, 0.9, 0.8, 0.7, 0.5)
    rng = np.random.default_rng(13)
    for q, qd in _states(13, 30):
        a, w = rng.normal(size=3), rng.normal(size=3)
        expected = (0.9 * np.array(m.inertia(q)) @ a + 0.8 * np.array(m.coriolis(q, qd)) @ w
                    + 0.7 * np.array(m.gravity(q)) + 0.5 * np.array(m.friction(qd)))
        _close(np.array(nom.inverse(q, qd, w, a)), expected, rel=1e-12)


def test_model_error_paper_form() -> None:
    """E = 0.1 D θ̈r + 0.1 C θ̇r + 0.1 G + 0.05 τ_L for the Section 5 nominal model."""
    m = ExcavatorModel(MachineParams())
    nom = NominalModel(m, 0.9, 0.9, 0.9, 0.0)
    rng = np.random.default_rng(14)
    for q, qd in _states(14, 30):
        qdr, qddr, tl = rng.normal(size=3), rng.normal(size=3), rng.normal(size=3) * 1e4
        expected = (0.1 * np.array(m.inertia(q)) @ qddr + 0.1 * np.array(m.coriolis(q, qd)) @ qdr
                    + 0.1 * np.array(m.gravity(q)) + 0.05 * tl)
        got = model_error(m, nom, q, qd, qdr, qddr, tl, 0.95 * tl)
        _close(np.array(got), expected, rel=1e-9)


def test_array_evaluation_matches_the_scalar_one(machine: MachineParams) -> None:
    """xp=numpy evaluates the same expressions on arrays of states (the analysis's E)."""
    m = ExcavatorModel(machine)
    nom = NominalModel(ExcavatorModel(machine), 0.9, 0.8, 0.7, 0.5)
    rng = np.random.default_rng(15)
    states = _states(15, 50)
    q = np.array([s[0] for s in states]).T
    qd = np.array([s[1] for s in states]).T
    w, a, tl = rng.normal(size=(3, 50)), rng.normal(size=(3, 50)), rng.normal(size=(3, 50))
    got = np.array(model_error(m, nom, q, qd, w, a, tl, 0.95 * tl, xp=np))
    want = np.array([model_error(m, nom, q[:, i], qd[:, i], w[:, i], a[:, i], tl[:, i],
                                 0.95 * tl[:, i]) for i in range(50)]).T
    _close(got, want, rel=1e-12)
    _close(np.array(m.inverse(q, qd, w, a, xp=np)),
           np.array([m.inverse(q[:, i], qd[:, i], w[:, i], a[:, i]) for i in range(50)]).T,
           rel=1e-12)
