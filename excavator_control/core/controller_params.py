"""The controller's parameters (:class:`ControllerParams`, re-exported by
:mod:`excavator_control.core.params`): the SMC / ASMC of paper Section 4 and its named options."""
from __future__ import annotations

import math
from dataclasses import dataclass

from .params_base import JOINTS, RATE_HI, TAU_HI, TORQUE_LIMIT, ParameterError, _f, _Params


@dataclass(frozen=True)
class ControllerParams(_Params):
    """SMC / ASMC of paper Section 4 with the Section 5 gains, plus named options.

    Every value that reaches the commanded torque is bounded (``lo``/``hi``), with the
    reason in its ``doc``; the output itself is bounded by the finite ``torque_limit``.
    """

    SECTION = 'controller'
    law: str = _f('smc', "'smc': Ks sign(s) with constant Ks; 'asmc': Ks Phi(s), "
                  "dKs/dt = Gamma s Phi(s)", choices=('smc', 'asmc'))
    joints: tuple[str, ...] = _f(JOINTS, 'order of the effort command values',
                                 read_only=True)
    lambda_: tuple[float, ...] = _f((5.0, 5.0, 5.0), 'Lambda, sliding surface s = de + Lambda e '
                                    '(<= 1000: the surface time constant 1/Lambda must not be '
                                    'shorter than the 1 ms period)', lo=0.0, lo_open=True,
                                    hi=RATE_HI, unit='1/s')
    kp: tuple[float, ...] = _f((100.0, 100.0, 100.0), 'Kp (<= 1e6: at 1 rad/s of s it commands '
                               'the 1e6 N m bound of any joint; dt Kp / D > 2 is unstable at '
                               '1 ms for the bucket, D ~ 400 kg m^2)', lo=0.0, hi=TAU_HI,
                               unit='N m s/rad')
    ki: tuple[float, ...] = _f((100.0, 100.0, 100.0), 'Ki (<= 1e6: at 1 rad s of int s it '
                               'commands the 1e6 N m bound of any joint)', lo=0.0, hi=TAU_HI,
                               unit='N m/rad')
    ks: tuple[float, ...] = _f((20000.0, 1500.0, 1200.0), 'SMC switching gain Ks (<= 1e6 N m: '
                               'a torque, beyond what any joint of the machine exerts)',
                               lo=0.0, hi=TAU_HI, unit='N m')
    gamma: tuple[float, ...] = _f((1.5e6, 1e5, 1e5), 'ASMC adaptation rate Gamma (<= 1e9, '
                                  '~700x the paper: beyond, at |s| = 0.1 rad/s and a saturated '
                                  'Phi, Ks grows by more than 1e5 N m per 1 ms period)', lo=0.0,
                                  hi=1e9)
    estimate_gain: tuple[float, ...] = _f(
        (0.0, 0.0, 0.0), 'conditional integrator: a signed estimate Ê of E with dÊ/dt = '
        'estimate_gain * Ks Phi(s), added to the torque (paper: 0, off; <= 1000: a time '
        'constant not shorter than the 1 ms period)', lo=0.0, hi=RATE_HI, unit='1/s')
    estimate_window: float = _f(4.0, 'Ê integrates only while slope*|s|/2 < estimate_window '
                                '(within a few boundary-layer widths)', lo=0.0, lo_open=True)
    ks0: tuple[float, ...] = _f((0.0, 0.0, 0.0), 'ASMC initial Ks (paper: 0; <= 1e6 N m and '
                                '<= ks_max: a torque, see ks)', lo=0.0, hi=TAU_HI, unit='N m')
    sigmoid_slope: float = _f(1.0, 'Phi(s) = 2/(1+exp(-slope*s)) - 1 (paper: 1; <= 1e6: a '
                              'boundary layer 2/slope below 2e-6 rad/s is sign(s), use law smc)',
                              lo=0.0, lo_open=True, hi=1e6)
    slope_margin: float = _f(0.0, 'if > 0, limit the sigmoid slope per step so the discrete '
                             'loop gain dt*Ks*slope/(2*D_eff) <= 1/slope_margin (paper: 0, off)',
                             lo=0.0)
    actuator_delay: float = _f(0.0, "the machine's transport delay from a command to its "
                               'torque, as the law is told it (plant.actuator_delay of the '
                               'simulated machine; excavator bridge check measures it); used '
                               'by a law with a discrete layer (slope_margin > 0), ignored by '
                               "the paper's (0: an ideal torque source; <= 1 s)", lo=0.0,
                               hi=1.0, unit='s')
    actuator_lag: float = _f(0.0, "the time constant of the machine's torque lag behind its "
                             'delayed command, as the law is told it (as actuator_delay)',
                             lo=0.0, hi=1.0, unit='s')
    predictor_bandwidth: float = _f(4.5, 'with an actuator told and the kalman estimator: the '
                                    'bandwidth of the predictor law\'s PD (omega^2 e + 1.4 '
                                    'omega de, at the state predicted through the commands in '
                                    'flight; 4.5 rad/s: 46 degrees of phase margin behind a 50 '
                                    'ms lag, docs/IMPROVED_ASMC.md; <= 50 rad/s)', lo=0.0,
                                    lo_open=True,
                                    hi=50.0, unit='rad/s')
    leakage: float = _f(0.0, 'sigma-modification: dKs/dt -= leakage*(Ks - ks0) (paper: 0; '
                        '<= 1000: leakage * dt > 2 makes the discrete Ks update diverge)',
                        lo=0.0, hi=RATE_HI, unit='1/s')
    estimator: str = _f('none', "state the law is evaluated at: 'none' (the measured θ, θ̇, "
                        "as the paper) or 'kalman' (per joint a steady-state Kalman filter on "
                        'the nominal model, state (θ, θ̇, d) with d the acceleration the model '
                        'does not explain, predicted with the commanded torque, corrected with '
                        'the measured θ and θ̇; its estimate feeds s and τm)',
                        choices=('none', 'kalman'))
    kf_q: tuple[float, ...] = _f((1.0, 1.0, 1.0), "estimator 'kalman': spectral density of d "
                                 '(a random walk) per joint, the filter\'s bias against noise '
                                 '(> 0: q = 0 makes d a constant the filter stops learning; '
                                 '<= 1e6: beyond, the filter corrects nearly the whole '
                                 'measurement every period at 1 ms and no longer filters)',
                                 lo=0.0, lo_open=True, hi=1e6, unit='rad^2/s^5')
    sensor_noise_q: float = _f(5e-4, "estimator 'kalman': design standard deviation of the "
                               'θ noise (the filter\'s R, and the initial online noise '
                               'estimate) (> 0: R must be positive definite; <= 0.1 rad: a '
                               'worse encoder is no measurement of the pose)', lo=0.0,
                               lo_open=True, hi=0.1, unit='rad')
    sensor_noise_qd: float = _f(5e-3, "estimator 'kalman': design standard deviation of the "
                                'θ̇ noise (as sensor_noise_q) (> 0: R positive definite; <= 1 '
                                'rad/s: ten times the paper plan\'s fastest joint)', lo=0.0,
                                lo_open=True, hi=1.0, unit='rad/s')
    noise_time: float = _f(0.5, "estimator 'kalman': time constant of the online estimate of "
                           'the sensor noise (third differences of θ, second differences of '
                           'θ̇) (> 0; <= 100 s: longer than any run, the estimate would never '
                           'move from its design value)', lo=0.0, lo_open=True, hi=100.0,
                           unit='s')
    noise_budget: tuple[float, ...] = _f(
        (math.inf,) * 3, "estimator 'kalman': torque-noise budget β per joint: the layer's "
        'linear gain Ks·slope/2 is kept <= β / σ_s, σ_s the noise of the estimated s from the '
        "online noise estimate through the filter's noise transfer (.inf: off; > 0: a zero "
        'budget is a layer of zero gain, use law smc with Ks 0 instead; finite values need '
        "estimator 'kalman')", lo=0.0, lo_open=True, allow_inf=True, unit='N m')
    estimate_damping: float = _f(0.0, 'if > 0 (c_ω), the rate of Ê is limited to Ks·slope / '
                                 '(2 c_ω D_eff) so the PI on s, D λ² + L λ + ω L, keeps a '
                                 'damping >= sqrt(2)/2 for c_ω = 2 whatever the layer gain L '
                                 '(0: off, the fixed estimate_gain; <= 100: beyond, Ê is '
                                 'slower than the layer by two decades and barely integrates)',
                                 lo=0.0, hi=100.0)
    estimate_at_bound: bool = _f(False, 'Ê also integrates while Ks sits at ks_max (the '
                                 'bounded switching term can give no more; without it Ê '
                                 'freezes exactly then)')
    dead_zone: tuple[float, ...] = _f((0.0, 0.0, 0.0), 'no adaptation of Ks while |s| <= '
                                      'dead_zone (paper: 0)', lo=0.0, unit='rad/s')
    ks_max: tuple[float, ...] = _f((math.inf,) * 3, 'upper bound of adaptive Ks (paper: none; '
                                   '.inf allowed: Ks is the law\'s memory, what it commands is '
                                   'bounded by the finite torque_limit)', lo=0.0,
                                   allow_inf=True, unit='N m')
    integral_limit: tuple[float, ...] = _f((math.inf,) * 3, 'bound of |int s dt| (paper: none; '
                                           '.inf allowed: the integral is the law\'s memory, '
                                           'what it commands is bounded by the finite '
                                           'torque_limit)', lo=0.0, lo_open=True,
                                           allow_inf=True, unit='rad')
    torque_limit: tuple[float, ...] = _f(
        TORQUE_LIMIT, 'per-joint |tau| limit of every output (law and HOLD): a 20 t '
        "excavator's capability, cylinder force at the 35 MPa relief pressure times the "
        'moment arm (boom, stick, bucket: 500, 250, 150 kN m; the paper_smc run peaks at 137, '
        '38, 23 kN m); finite, <= 1e6 N m', lo=0.0, lo_open=True, hi=TAU_HI, unit='N m')
    stale_periods: int = _f(3, 'HOLD when no valid /joint_states for this many periods '
                            '(wall clock; <= 10000, 10 s at 1 ms: longer is a watchdog switched '
                            'off while the machine acts on its last command unobserved)', lo=1,
                            hi=10000)
    hold_output: str = _f('pose', "torque in HOLD: 'pose' (hold the pose where HOLD began: "
                          "nominal gravity and soil compensation plus the PD hold_kp/hold_kd "
                          "on that pose, within torque_limit), 'gravity' (nominal G0 at the "
                          "last measured pose), 'zero', or 'silent' (stop publishing; the "
                          "machine's own watchdog acts)",
                          choices=('pose', 'gravity', 'zero', 'silent'))
    hold_kp: tuple[float, ...] = _f((2.0e6, 1.0e6, 2.0e5), "hold_output 'pose': stiffness of "
                                    'the PD on the pose where HOLD began (<= 1e8: its torque '
                                    'is bounded by torque_limit; 1e8 reaches 1e6 N m at 10 '
                                    'mrad)', lo=0.0, hi=1e8, unit='N m/rad')
    hold_kd: tuple[float, ...] = _f((4.0e5, 1.0e5, 2.0e4), "hold_output 'pose': damping of "
                                    'the PD on the pose where HOLD began (<= 1e7: 1e7 reaches '
                                    '1e6 N m at 0.1 rad/s)', lo=0.0, hi=1e7,
                                    unit='N m s/rad')
    resume_blend: float = _f(0.5, 'on leaving HOLD, blend the reference from the measured '
                             'state back onto the plan over this time at most: over 5 times '
                             'the HOLD, at least 20 periods (a short HOLD barely moved the '
                             'arm off the plan) (0: back onto the plan at once; <= 10 s, '
                             'longer than the dig)', lo=0.0, hi=10.0, unit='s')
    start_blend: float = _f(0.5, 'realtime: at activation and at a late start the reference '
                            'begins at the measured pose and blends into the plan over this '
                            'time (<= 10 s, longer than the dig)', lo=0.0, hi=10.0, unit='s')
    velocity_max: tuple[float, ...] = _f((1.0, 1.0, 2.0), 'a trajectory with a point velocity '
                                         'beyond this is refused (<= 10 rad/s, beyond any '
                                         'excavator joint; the paper plan peaks at 0.10, 0.37, '
                                         '0.27 rad/s)', lo=0.0, lo_open=True, hi=10.0,
                                         unit='rad/s')
    acceleration_max: tuple[float, ...] = _f((5.0, 5.0, 10.0), 'a trajectory with a point '
                                             'acceleration beyond this is refused (<= 100 '
                                             'rad/s^2; the paper plan peaks at 0.13, 0.61, '
                                             '0.50 rad/s^2)', lo=0.0, lo_open=True, hi=100.0,
                                             unit='rad/s^2')
    position_min: tuple[float, ...] = _f((-2 * math.pi,) * 3, 'joint-angle lower limits: HOLD '
                                         'beyond them (within [-2 pi, 2 pi]: one turn either '
                                         'way, the model is not periodic)', lo=-2 * math.pi,
                                         hi=2 * math.pi, unit='rad')
    position_max: tuple[float, ...] = _f((2 * math.pi,) * 3, 'joint-angle upper limits: HOLD '
                                         'beyond them (within [-2 pi, 2 pi], above '
                                         'position_min)', lo=-2 * math.pi, hi=2 * math.pi,
                                         unit='rad')
    nominal_d: float = _f(0.9, 'D0 = nominal_d * D (paper: 0.9; <= 2: a nominal model, not '
                          'another machine)', lo=0.0, hi=2.0)
    nominal_c: float = _f(0.9, 'C0 = nominal_c * C (paper: 0.9; <= 2: a nominal model, not '
                          'another machine)', lo=0.0, hi=2.0)
    nominal_g: float = _f(0.9, 'G0 = nominal_g * G (paper: 0.9; <= 2: a nominal model, not '
                          'another machine)', lo=0.0, hi=2.0)
    nominal_b: float = _f(0.0, 'B0 = nominal_b * B (paper: friction neglected, 0; <= 2: a '
                          'nominal model, not another machine)', lo=0.0, hi=2.0)
    nominal_soil: float = _f(0.95, 'tau_L0 = nominal_soil * tau_L (paper: 0.95; <= 2: a nominal '
                             'model, not another soil)', lo=0.0,
                             hi=2.0)

    def _check(self) -> None:
        bad = [j for j in range(3) if self.position_min[j] >= self.position_max[j]]
        if bad:
            raise ParameterError(f'controller: position_min must be below position_max for '
                                 f'joints {[self.joints[j] for j in bad]}')
        if len(set(self.joints)) != len(self.joints):
            raise ParameterError(f'controller.joints: names must be unique, got '
                                 f'{list(self.joints)}')
        if self.estimator == 'none' and any(math.isfinite(b) for b in self.noise_budget):
            raise ParameterError("controller.noise_budget: a finite budget needs estimator "
                                 "'kalman' (σ_s is the noise of the filter's s)")
        bad = [j for j in range(3) if self.ks0[j] > self.ks_max[j]]
        if bad:
            raise ParameterError(f'controller: ks0 must not exceed ks_max for joints '
                                 f'{[self.joints[j] for j in bad]}')
