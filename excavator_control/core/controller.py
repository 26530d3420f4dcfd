"""Builders from a :class:`RunConfig` and the controller's per-state step.

The controller node and the offline run both call :meth:`ControllerCore.step`
for each state, so their arithmetic is the same, in the same order.
"""
from __future__ import annotations

import math
from typing import Sequence

from .laws import ControllerState, SlidingModeController, StepOutput
from .interfaces import ns_seconds, seconds_ns
from .model import ExcavatorModel, NominalModel, solve_sym3
from .params import ControllerParams, MachineParams, RunConfig, SoilParams, TaskParams
from .soil import SoilLoad
from .trajectory import JointTrajectoryData, Plan, TrajectorySampler, hermite5, plan

#: the HOLD PID on a machine with an actuator (controller.actuator_delay/_lag > 0): the phase
#: margin it keeps at its crossover ωc [rad], and its zeros: ωc / HOLD_ZERO, ωc / HOLD_INTEGRAL
HOLD_MARGIN = math.radians(45.0)
HOLD_ZERO = 3.0
HOLD_INTEGRAL = 8.0
#: the longest time between two HOLD outputs the integral takes [s] (a gap is not integrated)
HOLD_INTEGRAL_DT = 0.1
#: the actuator (delay, lag) [s] a HOLD is designed for where the controller is told of none
#: and the machine may have one: a hydraulic machine's, up to 50 ms dead time and 100 ms lag
#: (the HOLD PID keeps its phase margin on any machine at or below both): the bridge check's
#: hold and step phases, and HOLD after the tracking guard held a law told of no actuator
#: (it lost the arm: the machine is slower than the law assumes)
ASSUMED_ACTUATOR = (0.05, 0.1)


def hold_gains(delay: float, lag: float, w_max: float) -> tuple[float, float, float]:
    """(kp, kd, ki) [1/s^2, 1/s, 1/s^3] of the HOLD PID in acceleration, ``kd (s + ωc /
    HOLD_ZERO) (s + ωc / HOLD_INTEGRAL) / s``, behind a dead time ``delay`` and a first-order
    lag ``lag`` [s]: the loop ``C(s) e^(-delay s) / ((1 + lag s) s^2)`` crosses over at the
    ωc (at most ``w_max``) that keeps the phase margin HOLD_MARGIN (the delay takes ωc delay
    of phase, the lag atan(ωc lag))."""
    lead = math.atan(HOLD_ZERO) + math.atan(HOLD_INTEGRAL) - 0.5 * math.pi - HOLD_MARGIN
    lo, hi = 0.0, w_max
    if delay * w_max + math.atan(lag * w_max) > lead:
        for _ in range(60):             # the phase taken is increasing in ω: bisect
            w = 0.5 * (lo + hi)
            if w * delay + math.atan(w * lag) > lead:
                hi = w
            else:
                lo = w
    else:
        lo = w_max
    wz, wi = lo / HOLD_ZERO, lo / HOLD_INTEGRAL
    kd = lo ** 3 * math.sqrt(1.0 + (lo * lag) ** 2) / (math.hypot(wz, lo) * math.hypot(wi, lo))
    return kd * (wz + wi), kd, kd * wz * wi


class ControllerCore:
    """Reference sampling + control law for states stamped in integer nanoseconds.

    Time base: a trajectory stamped 0 starts "now" (the convention of
    joint_trajectory_controller): at :meth:`start` (the first state after activation) or,
    when one arrives while running, at the last state's stamp. A non-zero stamp is absolute;
    one that has passed at the first :meth:`start` is moved there too (a late start begins
    the dig, it does not jump into its middle). ``epoch_ns`` is the shift given to the plan;
    the nominal soil schedule (``soil.start_time``) is counted from it, so a plan and its dig
    move together.
    """

    def __init__(self, law: SlidingModeController) -> None:
        self.law = law
        self.sampler: TrajectorySampler | None = None
        self.pending: TrajectorySampler | None = None    # replaces sampler from its start
        self._zero_stamped = False                         # sampler stamped 0, not yet placed
        self._placed = False                               # start() placed the plan once
        self.epoch_ns = 0
        self.last_ns: int | None = None
        self.hold_pose: tuple | None = None
        self._hold_x: tuple | None = None     # the last hold: (θ, θ̇, τ, t_ns)
        self._hold_pd: tuple | None = None    # the HOLD PID at a pose (:meth:`hold_pd`)
        self._hold_i: tuple | None = None     # (t_ns, ∫(θh − θ) dt): the HOLD integral
        self._blend: tuple | None = None
        #: the actuator HOLD is designed for when the controller is told of none (None: the
        #: configured PD; :data:`ASSUMED_ACTUATOR` once the tracking guard held)
        self.hold_assumed: tuple[float, float] | None = None

    def check_trajectory(self, traj: JointTrajectoryData) -> JointTrajectoryData:
        """``traj`` in the order of our joints, or ValueError: a point outside the joint
        limits (``position_min``/``position_max``), faster than ``velocity_max`` or
        ``acceleration_max`` (each point; the quintic between two points is not checked)."""
        p = self.law.params
        tr = traj.reorder(p.joints)
        for name, arr, lo, hi, unit in (
                ('position', tr.positions, p.position_min, p.position_max, 'rad'),
                ('velocity', tr.velocities, tuple(-v for v in p.velocity_max), p.velocity_max,
                 'rad/s'),
                ('acceleration', tr.accelerations, tuple(-a for a in p.acceleration_max),
                 p.acceleration_max, 'rad/s^2')):
            for j, joint in enumerate(p.joints):
                col = arr[:, j]
                bad = (col < lo[j]) | (col > hi[j])
                if bad.any():
                    i = int(bad.argmax())
                    raise ValueError(
                        f'trajectory point {i}: {joint} {name} {float(col[i]):.6g} {unit} '
                        f'outside [{lo[j]:.6g}, {hi[j]:.6g}]')
        return tr

    def set_trajectory(self, traj: JointTrajectoryData, now_ns: int | None = None) -> None:
        """Take a checked trajectory (:meth:`check_trajectory`). Before the first state it
        becomes the plan at once; later (``now_ns``: the last state's stamp) it replaces the
        plan from its start (stamp 0: from ``now_ns``), with the reference blended from the
        old one; a start before ``now_ns`` is refused (ValueError)."""
        tr = self.check_trajectory(traj)
        if now_ns is None or self.sampler is None:
            self.sampler = TrajectorySampler(tr)
            self._zero_stamped = tr.start_ns == 0
            self.pending = None
            return
        if tr.start_ns == 0:
            tr = tr.shifted(now_ns)
        elif tr.start_ns < now_ns:
            raise ValueError(f'trajectory starts at {ns_seconds(tr.start_ns):.9g} s, before '
                             f'the last state ({ns_seconds(now_ns):.9g} s)')
        self.pending = TrajectorySampler(tr)

    def start(self, t_ns: int, q: Sequence[float], qd: Sequence[float], blend: float) -> int:
        """Activation on the state ``t_ns`` (realtime): the plan starts here if it was
        stamped 0 or its start has passed (the first time: a controller that starts late
        does not jump into the middle of the dig; later activations go on in the plan's
        time), and the reference starts at the measured state, blended into the plan over
        ``blend`` s at least (see :meth:`resync`). Returns the shift given to the plan
        [ns] (0: it keeps its stamp)."""
        if self.sampler is None:
            raise RuntimeError('no trajectory yet')
        shift = 0
        start_ns = self.sampler.traj.start_ns
        if self._zero_stamped or (not self._placed and start_ns < t_ns):
            shift = t_ns - start_ns
            self.sampler = TrajectorySampler(self.sampler.traj.shifted(t_ns))
            self.epoch_ns += shift
            self._zero_stamped = False
        self._placed = True
        self.resync(t_ns, q, qd, blend)
        return shift

    def adopt(self, old: 'ControllerCore') -> None:
        """Take over ``old``'s plan, time base, HOLD and blend, and the law's ∫s dt, Ks
        (ASMC: the adapted Ks; SMC: Ks is this law's constant gain) and Ê, and the Kalman
        state estimate when both laws have one: a controller rebuilt after a parameter change
        goes on where the old one was."""
        self.sampler, self.pending = old.sampler, old.pending
        self._zero_stamped, self._placed, self.epoch_ns = (old._zero_stamped, old._placed,
                                                           old.epoch_ns)
        self.last_ns, self.hold_pose, self._hold_x = old.last_ns, old.hold_pose, old._hold_x
        self._hold_i, self.hold_assumed = old._hold_i, old.hold_assumed
        self._blend = old._blend                  # a blend in progress goes on
        p, st = self.law.params, old.law.state
        ks = list(st.ks) if p.law == 'asmc' else list(p.ks)
        self.law.reset(ControllerState(list(st.integral), ks, list(st.estimate)))
        if old.law.params.estimator == p.estimator == 'kalman':
            self.law.xk = old.law.xk              # the state estimate goes on

    @property
    def placed(self) -> bool:
        """True once :meth:`start` has placed the plan in the machine's time."""
        return self._placed

    def reset(self) -> None:
        self.law.reset()
        self.last_ns = None
        self._blend = None
        self.hold_pose = None
        self._hold_i = None
        self.hold_assumed = None

    def resync(self, t_ns: int, q: Sequence[float], qd: Sequence[float],
               blend: float | None = None) -> None:
        """Re-synchronise the reference to the measured state (used when leaving HOLD).

        The reference becomes plan + offset, the offset a quintic from
        (θ − θd, θ̇ − θ̇d, 0) at ``t_ns`` to zero over ``blend`` (default
        ``resume_blend``): e = ė = 0 at the first step, so s = 0 and the torque has no jump
        from the tracking terms. The time since the last answered state is not integrated
        (∫s, Ks, Ê were frozen).
        """
        if self.sampler is None:
            raise RuntimeError('no trajectory yet')
        self.last_ns = None
        self.hold_pose = None
        self._hold_x = None
        self._hold_i = None
        self.law.reset_estimator()      # the law was not stepped: its filter restarts here
        dur_s = self.law.params.resume_blend if blend is None else blend
        if dur_s <= 0:
            self._blend = None
            return
        self._switch(t_ns)
        p, v, _ = self.sampler.sample(t_ns)
        self._blend_from(t_ns, q, qd, p, v, dur_s)

    def _blend_from(self, t_ns: int, q0: Sequence[float], qd0: Sequence[float],
                    p: Sequence[float], v: Sequence[float], dur_s: float) -> None:
        """The reference is (q0, qd0) at ``t_ns`` and blends into the plan's (p, v) over
        ``dur_s`` at least (longer where :meth:`blend_time` asks for it)."""
        d0 = tuple(a - b for a, b in zip(q0, p))
        dv0 = tuple(a - b for a, b in zip(qd0, v))
        dur = seconds_ns(max(dur_s, self.blend_time(d0)))
        self._blend = (t_ns, dur, d0, dv0, tuple(q0), tuple(qd0))

    #: the blend's own share of ``velocity_max`` / ``acceleration_max``: the plan and the
    #: tracking error come on top of it
    BLEND_SHARE = 0.5

    def blend_time(self, d0: Sequence[float]) -> float:
        """The shortest blend [s] that moves the reference by ``d0`` with the quintic's
        peak speed (1.875 |d0| / T) and acceleration (5.774 |d0| / T²) within
        :attr:`BLEND_SHARE` of ``velocity_max`` and ``acceleration_max``: a controller that
        starts far from the plan (a late start) brings the arm to it at a bounded speed."""
        p = self.law.params
        k = self.BLEND_SHARE
        return max(max(1.875 * abs(d) / (k * v), math.sqrt(5.774 * abs(d) / (k * a)))
                   for d, v, a in zip(d0, p.velocity_max, p.acceleration_max))

    def resume_blend(self, held_s: float, period: float) -> float:
        """The blend after a HOLD of ``held_s``: ``resume_blend`` at most, 5 times the
        HOLD, at least 20 periods (after a short HOLD the arm is barely off the plan; a long
        blend would track the blend instead of the plan)."""
        return min(self.law.params.resume_blend, max(20.0 * period, 5.0 * held_s))

    def _switch(self, t_ns: int) -> None:
        """A pending trajectory whose start has come replaces the plan; the reference goes
        on from where it was (position and velocity), blended over ``resume_blend``."""
        new = self.pending
        if new is None or t_ns < new.traj.start_ns:
            return
        p0, v0, _ = self._reference(t_ns)
        self.sampler, self.pending = new, None
        p, v, _ = new.sample(t_ns)
        if self.law.params.resume_blend > 0:
            self._blend_from(t_ns, p0, v0, p, v, self.law.params.resume_blend)
        else:
            self._blend = None

    def _reference(self, t_ns: int) -> tuple:
        ref = self.sampler.sample(t_ns)  # type: ignore[union-attr]
        if self._blend is None:
            return ref
        t0, dur, d0, dv0, q0, qd0 = self._blend
        if t_ns >= t0 + dur:
            self._blend = None
            return ref
        zero = (0.0, 0.0, 0.0)
        u = max(0.0, (t_ns - t0) / dur)
        op, ov, oa = hermite5(d0, dv0, zero, zero, zero, zero, ns_seconds(dur), u)
        acc = tuple(a + b for a, b in zip(ref[2], oa))
        if t_ns == t0:
            # the resumed state itself: θd = θ, θ̇d = θ̇ exactly (p + (θ − p) can differ
            # from θ by an ulp, and SMC's sign(s) would turn that into a ±Ks jump)
            return q0, qd0, acc
        return (tuple(a + b for a, b in zip(ref[0], op)), tuple(a + b for a, b in zip(ref[1], ov)),
                acc)

    def hold_begin(self, q: Sequence[float], qd: Sequence[float],
                   tau: Sequence[float] | None, t_ns: int | None) -> None:
        """HOLD begins after the last state ``q, qd`` (stamped ``t_ns``, answered with
        ``tau``): :meth:`hold_coast` predicts from there, and the pose held is the predicted
        one at its first call (where the arm is when HOLD begins); without a stamp, ``q``."""
        self.hold_pose = tuple(q)
        self._hold_x = None
        self._hold_i = None
        if t_ns is not None:
            self._hold_x = (tuple(q), tuple(qd), None if tau is None else tuple(tau), t_ns)
            self.hold_pose = None          # the predicted pose at the first hold_coast

    def hold_coast(self, t_ns: int) -> tuple[float, float, float] | None:
        """The safe output in HOLD when no state came since the last call: 'pose' acts on
        the state the nominal model predicts from the last one under the torque held since
        (semi-implicit Euler over the time between the two calls), so the arm is braked and
        held without measurements and without pushing on a stale velocity; the other outputs
        do not depend on the velocity (last pose)."""
        mode = self.law.params.hold_output
        if mode in ('zero', 'silent'):
            return self.hold_torque((0.0, 0.0, 0.0))
        x = self._hold_x
        if x is None:
            return None
        q, qd, tau, t0 = x
        if mode == 'gravity' or tau is None:
            return self.hold_torque(q, (0.0, 0.0, 0.0), t_ns)
        dt = ns_seconds(max(0, t_ns - t0))
        nom = self.law.nominal
        b = nom.inverse(q, qd, qd, (0.0, 0.0, 0.0))          # C0 θ̇ + G0 + B0
        rhs = [tau[j] - b[j] for j in range(3)]
        p = self.law.params
        if self.law.soil is not None and p.nominal_soil != 0.0:
            tl = self.law.soil.torque(q, ns_seconds(t0 - self.epoch_ns))
            rhs = [rhs[j] - p.nominal_soil * tl[j] for j in range(3)]
        (d11, d12, d13), (_, d22, d23), (_, _, d33) = nom.inertia(q)
        qdd = solve_sym3(d11, d12, d13, d22, d23, d33, *rhs)
        qd = tuple(qd[j] + dt * qdd[j] for j in range(3))
        q = tuple(q[j] + dt * qd[j] for j in range(3))
        return self.hold_torque(q, qd, t_ns)     # (the first call sets the hold pose)

    def hold_torque(self, q: Sequence[float], qd: Sequence[float] = (0.0, 0.0, 0.0),
                    t_ns: int | None = None) -> tuple[float, float, float] | None:
        """The safe output in HOLD at the measured state (None: publish nothing).

        'pose': nominal gravity G0(θ) and soil torque τ_L0(θ, t), the law's learned
        terms frozen in HOLD (Ki ∫s dt + Ê: what it had found missing in the model, so the
        torque steps less at release), plus the PD ``hold_kp (θh − θ) − hold_kd θ̇`` on
        the pose θh where HOLD began (:attr:`hold_pose`, set on the first call) — on a
        machine with an actuator (``actuator_delay``/``_lag``) D0(θh) times the PID of
        :meth:`hold_pd` (its integral over the stamps ``t_ns``) — within ``torque_limit``;
        'gravity': G0(θ); 'zero'; 'silent'."""
        p = self.law.params
        mode = p.hold_output
        if mode == 'silent':
            return None
        if mode == 'zero':
            return 0.0, 0.0, 0.0
        g = self.law.nominal.model.gravity(q)
        k = self.law.nominal.kg
        tau = [k * g[0], k * g[1], k * g[2]]
        if mode == 'gravity':
            if t_ns is not None:
                self._hold_x = (tuple(q), tuple(qd), None, t_ns)
            return tau[0], tau[1], tau[2]
        if self.hold_pose is None:
            self.hold_pose = tuple(q)
        pid = self.hold_pd()
        soil = self.law.soil
        if soil is not None and p.nominal_soil != 0.0 and t_ns is not None:
            # behind an actuator, the soil's torque where this output acts: delay + lag later
            ahead = 0 if pid is None else seconds_ns(pid[4][0] + pid[4][1])
            tl = soil.torque(q, ns_seconds(t_ns + ahead - self.epoch_ns))
            tau = [tau[j] + p.nominal_soil * tl[j] for j in range(3)]
        st = self.law.state        # the law's learned terms, frozen in HOLD: Ki ∫s dt + Ê
        if pid is None:
            pd = [p.hold_kp[j] * (self.hold_pose[j] - q[j]) - p.hold_kd[j] * qd[j]
                  for j in range(3)]
        else:                      # the PID in acceleration, through D0 at the pose
            d, (kp, kd, ki) = pid[1], pid[3]
            acc = self._hold_integral(q, t_ns, ki)
            a = [kp * (self.hold_pose[j] - q[j]) - kd * qd[j] + ki * acc[j] for j in range(3)]
            pd = [d[j][0] * a[0] + d[j][1] * a[1] + d[j][2] * a[2] for j in range(3)]
        out = []
        for j in range(3):
            tj = tau[j] + p.ki[j] * st.integral[j] + st.estimate[j] + pd[j]
            lim = p.torque_limit[j]
            out.append(tj if -lim <= tj <= lim else math.copysign(lim, tj))
        tau_out = (out[0], out[1], out[2])
        if t_ns is not None:
            self._hold_x = (tuple(q), tuple(qd), tau_out, t_ns)
        return tau_out

    def _hold_integral(self, q: Sequence[float], t_ns: int | None, ki: float) -> tuple:
        """∫(θh − θ) dt of the HOLD PID, stepped to ``t_ns`` (each step at most
        HOLD_INTEGRAL_DT; each joint's ki ∫ within its torque_limit / D0_jj)."""
        t_last, acc = self._hold_i if self._hold_i is not None else (t_ns, (0.0, 0.0, 0.0))
        dt = 0.0 if t_ns is None or t_last is None else \
            min(HOLD_INTEGRAL_DT, ns_seconds(max(0, t_ns - t_last)))
        cap = self._hold_pd[2]
        acc = tuple(min(cap[j], max(-cap[j], acc[j] + dt * (self.hold_pose[j] - q[j])))
                    for j in range(3))
        self._hold_i = (t_ns if t_ns is not None else t_last, acc)
        return acc

    def hold_preload(self, q: Sequence[float], tau: Sequence[float]) -> None:
        """Start the HOLD integral where the HOLD at rest at ``q`` outputs ``tau`` (the torque
        acting, e.g. the effort the machine reports): the torque the nominal model misses is
        held from the first output, not found by the integral while the arm sags. No effect
        without an actuator told (no integral)."""
        if self.hold_pose is None:
            self.hold_pose = tuple(q)
        if self.hold_pd() is None:
            return
        self._hold_i = None
        base = self.hold_torque(q, (0.0, 0.0, 0.0))
        (d11, d12, d13), (_, d22, d23), (_, _, d33) = self._hold_pd[1]
        ki = self._hold_pd[3][2]
        acc = solve_sym3(d11, d12, d13, d22, d23, d33, *((tau[j] - base[j]) / ki
                                                         for j in range(3)))
        self._hold_i = (None, tuple(acc))

    def guard_held(self) -> None:
        """The tracking guard held the law: told of no actuator, HOLD is designed from now on
        for :data:`ASSUMED_ACTUATOR` (a law that lost the arm has a slower machine than it
        assumes, and the configured PD, stiff for an ideal machine, would not hold it)."""
        self.hold_assumed = ASSUMED_ACTUATOR
        self.law.reset()

    def hold_pd(self) -> tuple | None:
        """The HOLD PID on a machine with the actuator the controller is told of
        (``actuator_delay``/``_lag`` > 0), else of :attr:`hold_assumed`: (pose, D0 at the
        pose, integral caps, (kp, kd, ki) of :func:`hold_gains`, its crossover at most
        min_j hold_kd_j / D0_jj, the configured PD's, (delay, lag)); None without either
        (the configured PD ``hold_kp``/``hold_kd``)."""
        p = self.law.params
        act = (p.actuator_delay, p.actuator_lag)
        if act[0] <= 0.0 and act[1] <= 0.0:
            if self.hold_assumed is None:
                return None
            act = self.hold_assumed
        pose = self.hold_pose
        if self._hold_pd is None or self._hold_pd[0] != pose or self._hold_pd[4] != act:
            d = self.law.nominal.inertia(pose)
            w_max = min(p.hold_kd[j] / d[j][j] for j in range(3))
            gains = hold_gains(act[0], act[1], w_max)
            caps = tuple(p.torque_limit[j] / (d[j][j] * gains[2]) for j in range(3))
            self._hold_pd = (pose, d, caps, gains, act)
        return self._hold_pd

    def step(self, t_ns: int, q: Sequence[float], qd: Sequence[float],
             adapt: bool = True) -> tuple[StepOutput, tuple]:
        """Answer the state at ``t_ns``; returns the law's output and (θd, θ̇d, θ̈d)."""
        if self.sampler is None:
            raise RuntimeError('no trajectory yet')
        if self.last_ns is not None and t_ns < self.last_ns:
            raise ValueError(f'state stamp went backwards: {t_ns} ns after {self.last_ns} ns')
        dt = 0.0 if self.last_ns is None else ns_seconds(t_ns - self.last_ns)
        if self.pending is not None:
            self._switch(t_ns)
        ref = self._reference(t_ns)
        out = self.law.update(ns_seconds(t_ns - self.epoch_ns), dt, q, qd, ref[0], ref[1],
                              ref[2], adapt=adapt)
        self.last_ns = t_ns
        return out, ref


def soil_load(machine: MachineParams, soil: SoilParams, task: TaskParams,
              scale: float = 1.0) -> SoilLoad | None:
    return None if soil.form == 'none' else SoilLoad(machine, soil, task, scale)


def build_controller(machine: MachineParams, soil: SoilParams, task: TaskParams,
                     params: ControllerParams) -> ControllerCore:
    """The controller of a run: nominal model, nominal soil torque and the law."""
    nominal = NominalModel(ExcavatorModel(machine), params.nominal_d, params.nominal_c,
                           params.nominal_g, params.nominal_b)
    law = SlidingModeController(params, nominal, soil_load(machine, soil, task))
    return ControllerCore(law)


def build_plan(cfg: RunConfig) -> Plan:
    return plan(cfg.machine, cfg.planner, cfg.controller.joints)


def period_ns(cfg: RunConfig) -> int:
    return seconds_ns(cfg.loop.period)


def n_steps(cfg: RunConfig) -> int:
    """Number of control steps of a run (states answered: t = 0 .. duration - period)."""
    return int(round(cfg.loop.duration / cfg.loop.period))
