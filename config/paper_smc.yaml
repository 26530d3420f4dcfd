# Preset paper_smc: the classical SMC of Xu, Lv, Lu (2020), Section 5, exactly as printed.
# Parameters not listed keep the defaults of excavator_control/params.py, which are the paper's
# Section 5 values (machine, soil force, task, nominal model 0.9/0.9/0.9/0.95, Lambda, Kp, Ki,
# initial pose). `excavator params --preset paper_smc` prints the complete configuration.
/**:
  ros__parameters:
    soil:
      form: paper            # tau_L of Eq. (1) as printed
    loop:
      period: 0.001          # 1 ms control period
controller:
  ros__parameters:
    law: smc
    ks: [20000.0, 1500.0, 1200.0]     # Section 5 switching gain
