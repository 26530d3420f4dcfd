# Preset improved_asmc_v1: the first version of our adaptive sliding-mode law, on the measured state
# (not the paper's; improved_asmc is this law at a Kalman estimate, see docs/IMPROVED_ASMC.md).
# It meets its targets with perfect measurements and chatters with sensor noise.
# Same machine, task, nominal model, Lambda, Kp, Ki, Gamma and initial pose as paper_asmc; it adds
#  - a discrete boundary layer: Phi(s) = tanh(slope*s/2) with the slope limited each step so that
#    dt*Ks*slope/(2*D_eff) <= 1/slope_margin (D_eff from the nominal inertia): as thin as the
#    control period allows, at every period;
#  - a conditional integrator: a signed estimate of E, dE^/dt = estimate_gain * Ks Phi(s), while
#    |s| is within estimate_window layer widths, so the average of the switching term moves into
#    a smooth estimate and s -> 0 without chattering;
#  - a dead zone against noise and a bound on Ks (projection) so Ks stays bounded;
#  - a smooth end of the reference: a 0.5 s quintic to rest after the line instead of a jump.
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
planner:
  ros__parameters:
    end_blend: 0.5
