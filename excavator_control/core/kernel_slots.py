"""The slots of the kernel's flat packs and states (:mod:`excavator_control.core.kernel`):
one table of names for the index of every value the compiled and interpreted kernels read."""

# -- machine pack (:func:`kernel.machine_pack`) ---------------------------------------------------
M_D33, M_D22C, M_D11C, M_D12C_D33 = 0, 1, 2, 3
M_A34, M_A24, M_A23, M_A2R3 = 4, 5, 6, 7            # mbu a3 r4, mbu a2 r4, mbu a2 a3, mst a2 r3
M_GBU_A2, M_GST_A2, M_GBU_A3, M_GBU_R4, M_GST_R3, M_GBO_R2 = 8, 9, 10, 11, 12, 13
M_AL2, M_AL3, M_AL4 = 14, 15, 16
M_B2, M_B3, M_B4 = 17, 18, 19
M_A1, M_A2, M_A3, M_A4, M_R2, M_R3, M_R4 = 20, 21, 22, 23, 24, 25, 26
M_G, M_MBO, M_MST, M_MBU = 27, 28, 29, 30
M_LEN = 31

# -- soil pack (:func:`kernel_soil.soil_pack`) --------------------------------------------------
SOIL_NONE, SOIL_PAPER, SOIL_JACOBIAN = 0.0, 1.0, 2.0
SOIL_FORMS = {'none': SOIL_NONE, 'paper': SOIL_PAPER, 'jacobian': SOIL_JACOBIAN}
S_FORM, S_SCALE, S_T0, S_T1, S_CD, S_SD = 0, 1, 2, 3, 4, 5
S_FXT, S_FZT, S_FXN, S_FZN, S_DG, S_STB, S_CTB = 6, 7, 8, 9, 10, 11, 12
S_A2, S_A3, S_A4, S_NC, S_C0 = 13, 14, 15, 16, 17

# -- law pack (:func:`kernel.law_pack`) ----------------------------------------------------------
P_ASMC, P_LAM, P_KP, P_KI, P_GAMMA, P_EGAIN, P_EWIN = 0, 1, 4, 7, 10, 13, 16
P_KS0, P_HALF, P_MARGIN, P_LEAK, P_DEAD, P_KSMAX, P_ILIM, P_TLIM = 17, 20, 21, 22, 23, 26, 29, 32
P_KD, P_KC, P_KG, P_KB, P_KSOIL, P_KSI = 35, 36, 37, 38, 39, 40
P_EST, P_BUDGET, P_CW, P_ATB, P_NTIME, P_VQ0, P_VV0 = 43, 44, 47, 48, 49, 50, 51
#: the machine's actuator as the law is told it (zeros for a law without a discrete layer)
P_ADEL, P_ALAG = 52, 53
#: the predictor law's bandwidth (:func:`kernel_predictor.predictor_law`) [rad/s]
P_PW = 54
#: the estimator's design for one period (:func:`kalman_design`): per joint j the gain
#: K (3×2, row-major) at ``P_KF + 6 j`` and the noise transfer (a, b) at ``P_NA + j``,
#: ``P_NB + j``; ``P_KFDT``: the period it was designed for (0: none)
P_KF, P_NA, P_NB, P_KFDT = 55, 73, 76, 79
P_LEN = 80

# -- the estimator's state (:func:`kernel_estimator.estimator_init`) -----------------------------
#: slots of the estimator's state (:func:`estimator_init`): θ̂, v̂, d̂, the nominal
#: acceleration a0 of the last torque, θm of the last 3 steps, θ̇m of the last 2, the
#: sensor-noise variance estimates V̂θ, V̂θ̇, the samples seen since (re)start (≤ 3); with an
#: actuator told, the torque ŷ estimated to act over the step that begins and the position
#: of the oldest command in flight in the law's queue; the predictor law's estimate of the
#: soil's scale (``nominal_soil`` at reset) and its steps since the (re)start
E_TH, E_V, E_D, E_A0, E_HQ1, E_HQ2, E_HQ3, E_HV1, E_HV2, E_VQ, E_VV, E_CNT = (
    0, 3, 6, 9, 12, 15, 18, 21, 24, 27, 30, 33)
E_Y, E_K, E_KS, E_NS = 34, 37, 38, 39
E_LEN = 40

# -- actuator pack (:func:`kernel_actuator.actuator_pack`) ---------------------------------------
#: ``A_ON`` 0: the ideal torque source (the command acts as it is); the delay in plant steps,
#: the lag's a = exp(-h/T), per joint the largest change of torque in one step (rate · h),
#: the torque limit and the dead band
A_ON, A_ND, A_LAG, A_DTAU, A_TLIM, A_DEAD = 0, 1, 2, 3, 6, 9
A_LEN = 12

# -- a whole run (:func:`kernel.run_closed_loop`) -------------------------------------------------
NS_PER_S = 1_000_000_000
#: slots of a run's metrics (:func:`run_closed_loop`'s ``out``)
R_DIVERGED, R_DIV_AT, R_TIP_MAX, R_TIP_MAX_LATE, R_TIP_SQ_LATE = 0, 1, 2, 3, 4
R_E_SQ, R_E_MAX, R_TV, R_PEAK, R_KS = 5, 8, 11, 14, 17
R_LEN = 20
#: slots of a recorded state (:func:`run_closed_loop`'s ``rec``, one row per state)
H_Q, H_QD, H_TAU, H_S, H_KS, H_INT, H_SW, H_TM, H_EFF = 0, 3, 6, 9, 12, 15, 18, 21, 24
H_LEN = 27
