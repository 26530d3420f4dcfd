# Preset paper_asmc: the adaptive SMC of Xu, Lv, Lu (2020), Section 4.2 / 5, exactly as printed:
# Phi(s) = 2/(1+exp(-s)) - 1 (unit slope), dKs/dt = Gamma s Phi(s), Ks(0) = 0, no leakage, no bound.
# Parameters not listed keep the defaults of excavator_control/params.py (the paper's values).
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
    sigmoid_slope: 1.0
