"""Offline closed loop: planner + controller + plant in one process, recorded like a DDS run.

Uses the same core objects, in the same order, as the three nodes in lockstep:
state k at t_k = k·period is published (and recorded), the controller answers
it, the plant integrates the command over one period. States k = 0 .. N are
answered, N = loop.duration / loop.period; the plant steps N times.

``joint_states`` effort is the torque held over the period that *ended* at the
stamp (zero at the first state): the torque being applied when that state was
measured.

The bag holds what the nodes publish, with the same names (resolved in ``namespace``, default
``/``): the per-step topics, the planner's plan and the plan in effect
(``controller/joint_trajectory``, the same plan: a lockstep controller tracks the plan as it
comes), and the configuration as the controller and the plant publish it
(``controller/config``, ``plant/config``; :mod:`excavator_control.config_topics`).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import bagio
from . import interfaces as itf
from .config_topics import controller_yaml, plant_yaml
from .loop import (build_controller, build_plan, build_plant, measurement_noise, n_steps,
                   period_ns)
from .params import RunConfig
from .trajectory import Plan


@dataclass
class RunLog:
    """Arrays of one run, one row per answered state."""

    joints: tuple[str, ...]
    t_ns: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    effort: np.ndarray          # torque held up to t (what /joint_states carries)
    tau: np.ndarray             # command answering the state at t
    q_ref: np.ndarray
    qd_ref: np.ndarray
    qdd_ref: np.ndarray
    s: np.ndarray
    integral: np.ndarray
    switching: np.ndarray
    ks: np.ndarray
    tau_m: np.ndarray
    soil: np.ndarray            # F, Ft, Fn [N] at t (true force acting on the plant)

    @property
    def t(self) -> np.ndarray:
        return self.t_ns / itf.NS_PER_S


def simulate(cfg: RunConfig, plan_: Plan | None = None,
             activate: bool = False) -> tuple[RunLog, Plan]:
    """Run the closed loop of ``cfg``; returns the log and the plan.

    ``activate``: start the controller on the first state as a realtime controller starts
    on its first state after activation (``ControllerCore.start``: the reference begins at
    the measured state and blends into the plan over ``start_blend``); a lockstep controller
    (the default) tracks the plan from its first point."""
    pl = plan_ if plan_ is not None else build_plan(cfg)
    ctrl = build_controller(cfg.machine, cfg.soil, cfg.planner, cfg.controller)
    ctrl.set_trajectory(pl.trajectory)
    plant = build_plant(cfg.machine, cfg.soil, cfg.planner, cfg.plant)
    soil = plant.model.soil
    n = n_steps(cfg) + 1
    h_ns = period_ns(cfg)
    noise = measurement_noise(cfg.plant, n)
    rows: list[tuple] = []
    for k in range(n):
        t_ns = plant.t_ns
        q, qd = plant.position, plant.velocity
        if noise is not None:   # the controller (and the recording) see the measured state
            nq, nqd = noise[0][k], noise[1][k]
            q = (q[0] + float(nq[0]), q[1] + float(nq[1]), q[2] + float(nq[2]))
            qd = (qd[0] + float(nqd[0]), qd[1] + float(nqd[1]), qd[2] + float(nqd[2]))
        applied = plant.applied
        if activate and k == 0:
            ctrl.start(t_ns, q, qd, cfg.controller.start_blend)
        out, ref = ctrl.step(t_ns, q, qd)
        f = soil.components(itf.ns_seconds(t_ns)) if soil is not None else (0.0, 0.0, 0.0)
        rows.append((q, qd, applied, out.tau, ref[0], ref[1], ref[2], out.s, out.integral,
                     out.switching, out.ks, out.tau_m, f))
        if k < n - 1:
            plant.step(out.tau, h_ns)
    cols = [np.array(c, dtype=float) for c in zip(*rows)]
    t_ns = np.arange(n, dtype=np.int64) * h_ns
    return RunLog(cfg.controller.joints, t_ns, *cols), pl


def write_bag(path: Path | str, cfg: RunConfig, log: RunLog, plan_: Plan,
              storage: str = 'mcap', namespace: str = '/') -> Path:
    """Write the run with the topics and types the nodes publish (see the module doc)."""
    names = list(log.joints)
    with bagio.BagWriter(path, storage, namespace=namespace) as bag:
        bag.write(itf.CONTROLLER_CONFIG, 0, bagio.string(controller_yaml(cfg)))
        bag.write(itf.PLANT_CONFIG, 0, bagio.string(plant_yaml(cfg.plant)))
        traj = bagio.joint_trajectory(plan_.trajectory)
        bag.write(itf.TRAJECTORY, 0, traj)
        bag.write(itf.CONTROLLER_TRAJECTORY, 0, traj)
        t = log.t_ns
        streams = [
            (itf.JOINT_STATES, bagio.encode_joint_states(t, names, log.q, log.qd, log.effort)),
            (itf.SOIL, bagio.encode_vector3_stamped(t, log.soil)),
            (itf.REFERENCE,
             bagio.encode_joint_states(t, names, log.q_ref, log.qd_ref, log.qdd_ref)),
            (itf.SLIDING,
             bagio.encode_joint_states(t, names, log.s, log.integral, log.switching)),
            (itf.GAINS, bagio.encode_joint_states(t, names, log.ks, None, log.tau_m)),
            (itf.COMMANDS, bagio.encode_answers(t, log.tau)),
        ]
        # per state, in the order the nodes publish: state and soil, then the controller's
        for i, ti in enumerate(t.tolist()):
            for topic, msgs in streams:
                bag.write_raw(topic, ti, msgs[i])
    return Path(path)


def summary(log: RunLog, cfg: RunConfig, settle: float = 1.0) -> str:
    """Short text summary of tracking errors (rad) and tip error (cm)."""
    from .kinematics import tip
    e = log.q_ref - log.q
    late = log.t >= settle
    rms = np.sqrt(np.mean(e**2, axis=0))
    rms_late = (np.sqrt(np.mean(e[late] ** 2, axis=0)) if late.any()
                else np.full(e.shape[1], np.nan))          # a run shorter than ``settle``
    mx = np.max(np.abs(e), axis=0)
    tip_e = [np.hypot(*np.subtract(tip(cfg.machine, a), tip(cfg.machine, b)))
             for a, b in zip(log.q, log.q_ref)]
    lines = [f'{"joint":<14}{"rms":>10}{"max":>10}{"rms>" + str(settle) + "s":>10}  [rad]']
    for j, name in enumerate(log.joints):
        lines.append(f'{name:<14}{rms[j]:>10.4g}{mx[j]:>10.4g}{rms_late[j]:>10.4g}')
    after = (f'{100 * max(np.array(tip_e)[late]):.3g} cm' if late.any() else
             'none: the run is shorter')
    lines.append(f'max tip error {100 * max(tip_e):.3g} cm (after {settle} s: {after})')
    return '\n'.join(lines)
