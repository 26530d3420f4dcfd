# Preset improved_asmc: our adaptive sliding-mode law (not the paper's; see docs/IMPROVED_ASMC.md),
# smooth and accurate on noisy measurements. Same machine, task, nominal model, Lambda, Kp, Ki,
# Gamma and initial pose as paper_asmc. The law of improved_asmc_v1:
#  - a discrete boundary layer: Phi(s) = tanh(slope*s/2) with the slope limited each step so that
#    dt*Ks*slope/(2*D_eff) <= 1/slope_margin (D_eff from the nominal inertia);
#  - a conditional integrator Ê of E, dÊ/dt = estimate_gain * Ks Phi(s) while |s| is within
#    estimate_window layer widths;
#  - a dead zone of the adaptation, a bound on Ks, a smooth end of the reference;
# evaluated at the estimate of a per-joint Kalman filter on the nominal model (state theta,
# theta dot and the unexplained acceleration d; predicted with the commanded torque, corrected
# with the measured theta and theta dot), plus
#  - a layer that knows the noise: its linear gain Ks*slope/2 <= noise_budget / sigma_s, sigma_s
#    the noise of the estimated s from an online estimate of the sensor noise;
#  - the rate of Ê limited to Ks*slope/(2*estimate_damping*D_eff) (damping >= 0.707);
#  - Ê integrating also while Ks sits at ks_max.
/**:
  ros__parameters:
    soil:
      form: paper
    loop:
      period: 0.001
controller:
  ros__parameters:
    law: asmc
    gamma: [1500000.0, 100000.0, 100000.0]
    ks0: [0.0, 0.0, 0.0]
    sigmoid_slope: 10000.0
    slope_margin: 2.0
    estimate_gain: [20.0, 20.0, 20.0]
    estimate_window: 4.0
    dead_zone: [0.001, 0.001, 0.001]
    ks_max: [150000.0, 30000.0, 15000.0]
    estimator: kalman
    kf_q: [0.0001, 0.003, 1.0]
    sensor_noise_q: 0.0005
    sensor_noise_qd: 0.005
    noise_time: 0.5
    noise_budget: [675.0, 100.0, 1000.0]
    estimate_damping: 2.0
    estimate_at_bound: true
planner:
  ros__parameters:
    end_blend: 0.5
