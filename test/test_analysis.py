"""Analysis: reading bags (alignment, joints by name), metrics against hand-computed values,
E from the recorded config (and the recorded soil force, or labelled an estimate), the run's
expected states (missing start, gaps, end), figures/report and ``excavator analyze``; the
configuration as it travels with the loop (controller/config, plant/config), given
(--config) or absent (what needs the model skipped and named), a run against its
simulation."""
from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from excavator_control.messages import codec, rosmsg
from excavator_control.messages import bagio
from excavator_control.core import interfaces as itf
from excavator_control.messages.config_topics import controller_yaml, plant_yaml
from excavator_control.analysis import (BagError, BagScan, load_run, metrics, metrics_for_bag,
                                        report)
from excavator_control.analysis.metrics import (model_error, power_fraction_above,
                                                total_variation_rate)
from excavator_control.tools.cli import main as cli_main
from excavator_control.core.model import ExcavatorModel
from excavator_control.sim.offline import simulate, write_bag
from excavator_control.core.params import JOINTS, RunConfig
from excavator_control.core.soil import paper_torque
from excavator_control.core.trajectory import JointTrajectoryData

DT = 0.001


def write_config(bag: Any, cfg: RunConfig, form: str = 'topics') -> None:
    """The configuration as the loop publishes it: controller/config and plant/config
    ('topics'), the controller's only ('controller'), an older recorder's run/config
    ('legacy'; the writer needs that topic) or none ('none')."""
    if form in ('topics', 'controller'):
        bag.write(itf.CONTROLLER_CONFIG, 0, rosmsg.string(controller_yaml(cfg)))
    if form == 'topics':
        bag.write(itf.PLANT_CONFIG, 0, rosmsg.string(plant_yaml(cfg.plant)))
    if form == 'legacy':
        bag.write(itf.RUN_CONFIG, 0, rosmsg.string(cfg.to_ros_yaml()))


def synthetic_bag(path: Path, n: int = 1000, *, cfg: RunConfig | None = None,
                  q: np.ndarray | None = None, e: np.ndarray | None = None,
                  qd: np.ndarray | None = None, qd_ref: np.ndarray | None = None,
                  qdd_ref: np.ndarray | None = None, tau: np.ndarray | None = None,
                  switching: np.ndarray | None = None, ks: np.ndarray | None = None,
                  omit: tuple[str, ...] = (), names: dict[str, list[str]] | None = None,
                  drop_commands: int = 0, t_ns: np.ndarray | None = None,
                  soil: np.ndarray | None = None, plan_start_ns: int | None = None,
                  unanswered: tuple[int, ...] = (), config: str = 'topics') -> Path:
    """A bag of n states every DT (or stamped ``t_ns``) with the loop's topics; e = q_ref - q.

    ``soil`` (n, 3): /plant/soil_force F, Ft, Fn per state (NaN rows: no message);
    ``plan_start_ns``: a /planner/joint_trajectory stamped there; ``unanswered``: states
    recorded on /joint_states only (no controller message); ``config``: how the
    configuration is recorded (:func:`write_config`)."""
    cfg = cfg or RunConfig(preset='synthetic')
    t_ns = np.arange(n, dtype=np.int64) * itf.seconds_ns(DT) if t_ns is None else t_ns
    zeros = np.zeros((n, 3))
    q = np.tile([0.1, -0.6, -1.2], (n, 1)) if q is None else q
    e = zeros if e is None else e
    q_ref = q + e
    qd = zeros if qd is None else qd
    qd_ref = zeros if qd_ref is None else qd_ref
    qdd_ref = zeros if qdd_ref is None else qdd_ref
    tau = zeros if tau is None else tau
    switching = zeros if switching is None else switching
    ks = np.ones((n, 3)) if ks is None else ks
    names = names or {}

    def js(topic: str, i: int, *cols: np.ndarray | None) -> Any:
        order = names.get(topic, list(JOINTS))
        idx = [list(JOINTS).index(x) for x in order if x in JOINTS]
        vals = [None if c is None else c[i][idx] for c in cols]
        return rosmsg.joint_state(int(t_ns[i]), order, *vals)

    with bagio.BagWriter(path, topics={**itf.TOPIC_TYPES, **itf.LEGACY_TYPES}) as bag:
        write_config(bag, cfg, config)
        if plan_start_ns is not None:
            bag.write(itf.TRAJECTORY, 0, rosmsg.joint_trajectory(JointTrajectoryData(
                JOINTS, plan_start_ns, (0, 10**9), np.tile(q[0], (2, 1)), np.zeros((2, 3)),
                np.zeros((2, 3)))))
        for i in range(n):
            t = int(t_ns[i])
            if itf.JOINT_STATES not in omit:
                bag.write(itf.JOINT_STATES, t, js(itf.JOINT_STATES, i, q, qd, zeros))
            if soil is not None and not np.isnan(soil[i]).all():
                bag.write(itf.SOIL, t, rosmsg.vector3_stamped(t, *soil[i]))
            if i in unanswered:
                continue
            if itf.REFERENCE not in omit:
                bag.write(itf.REFERENCE, t, js(itf.REFERENCE, i, q_ref, qd_ref, qdd_ref))
            if itf.SLIDING not in omit:
                bag.write(itf.SLIDING, t, js(itf.SLIDING, i, zeros, zeros, switching))
            if itf.GAINS not in omit:
                bag.write(itf.GAINS, t, js(itf.GAINS, i, ks, None, zeros))
            if itf.COMMANDS not in omit and i >= drop_commands:
                bag.write(itf.COMMANDS, t, rosmsg.float64_array(tau[i]))
    return path


def _joint(m: dict, key: str) -> list[float]:
    return [m['per_joint'][j][key] for j in JOINTS]


# -- tracking error ---------------------------------------------------------------------
def test_constant_error_rms_and_max(tmp_path: Path) -> None:
    c = np.array([0.01, -0.02, 0.005])
    bag = synthetic_bag(tmp_path / 'b', 1500, e=np.tile(c, (1500, 1)))
    m = metrics_for_bag(bag)
    assert _joint(m, 'rms_error_rad') == pytest.approx(np.abs(c), rel=1e-12)
    assert _joint(m, 'max_error_rad') == pytest.approx(np.abs(c), rel=1e-12)
    assert _joint(m, 'rms_error_settled_rad') == pytest.approx(np.abs(c), rel=1e-12)
    assert m['n_states'] == 1500
    assert m['duration_s'] == pytest.approx(1.499)
    # a run shorter than the settling time has no settled metrics
    short = metrics_for_bag(synthetic_bag(tmp_path / 's', 100))
    assert short['per_joint']['boom_joint']['rms_error_settled_rad'] is None
    assert short['tip']['max_error_settled_cm'] is None


def test_settling_time_splits_the_error(tmp_path: Path) -> None:
    n = 2000                                     # t = 0 .. 1.999 s; 1000 states before 1 s
    e = np.zeros((n, 3))
    e[:1000] = [0.04, 0.0, -0.03]
    e[1000:] = [0.001, 0.002, 0.0]
    m = metrics(load_run(synthetic_bag(tmp_path / 'b', n, e=e)), settle=1.0)
    assert _joint(m, 'rms_error_settled_rad') == pytest.approx([0.001, 0.002, 0.0], abs=1e-15)
    assert _joint(m, 'max_error_settled_rad') == pytest.approx([0.001, 0.002, 0.0], abs=1e-15)
    whole = np.sqrt((1000 * np.array([0.04, 0, 0.03]) ** 2
                     + 1000 * np.array([0.001, 0.002, 0]) ** 2) / n)
    assert _joint(m, 'rms_error_rad') == pytest.approx(whole, rel=1e-12)
    assert _joint(m, 'max_error_rad') == pytest.approx([0.04, 0.002, 0.03], rel=1e-12)


def test_tip_error_of_a_bucket_offset(tmp_path: Path) -> None:
    # all joints at 0: the arm lies along x1, the tip at a1 + a2 + a3 + a4; a bucket
    # error δ moves the tip on a circle of radius a4: chord 2 a4 sin(δ/2)
    delta = 0.05
    q = np.zeros((500, 3))
    e = np.tile([0.0, 0.0, delta], (500, 1))
    m = metrics_for_bag(synthetic_bag(tmp_path / 'b', 500, q=q, e=e))
    a4 = RunConfig().machine.a4
    assert m['tip']['max_error_cm'] == pytest.approx(100 * 2 * a4 * math.sin(delta / 2), rel=1e-9)
    assert m['tip']['rms_error_cm'] == pytest.approx(m['tip']['max_error_cm'], rel=1e-9)


# -- torque ---------------------------------------------------------------------------------
def test_torque_sinusoid_50hz_is_all_high_frequency(tmp_path: Path) -> None:
    n = 1000
    t = np.arange(n) * DT
    tau = np.stack([1000 + 500 * np.sin(2 * np.pi * 50 * t),
                    -300 + 20 * np.sin(2 * np.pi * 2 * t),
                    np.full(n, 7.0)], axis=1)
    m = metrics_for_bag(synthetic_bag(tmp_path / 'b', n, tau=tau))
    frac = _joint(m, 'torque_power_above_20hz')
    assert frac[0] == pytest.approx(1.0, abs=1e-4)      # Hann window: tiny leakage only
    assert frac[1] == pytest.approx(0.0, abs=1e-6)
    assert frac[2] == 0.0                            # constant: no power at all
    assert _joint(m, 'torque_peak_Nm') == pytest.approx([1500.0, 320.0, 7.0], rel=1e-6)


def test_torque_ramp_total_variation_rate(tmp_path: Path) -> None:
    n = 1001
    t = np.arange(n) * DT
    tau = np.stack([2500.0 * t, -40.0 * t, np.where(np.arange(n) % 2, 10.0, -10.0)], axis=1)
    m = metrics_for_bag(synthetic_bag(tmp_path / 'b', n, tau=tau))
    # ramp: Σ|Δτ| / T = slope; alternating ±10 each step: 20 per step / DT
    assert _joint(m, 'torque_tv_rate_Nm_per_s') == pytest.approx([2500.0, 40.0, 20.0 / DT],
                                                                 rel=1e-9)


def test_power_fraction_mixture() -> None:
    n, dt = 2000, 0.001
    t = np.arange(n) * dt
    x = 3.0 * np.sin(2 * np.pi * 5 * t) + 1.0 * np.sin(2 * np.pi * 100 * t)
    # powers 9/2 and 1/2: fraction above 20 Hz = 1 / 10 (to the detrending of a whole-period
    # sine, which takes a little of the 5 Hz power away: 0.1 within 2e-3)
    assert power_fraction_above(x, dt) == pytest.approx(0.1, abs=2e-3)
    assert total_variation_rate(np.array([[0.0], [1.0], [0.0]]), np.array([0, 1, 2.0])) == 1.0


def test_power_fraction_ignores_the_record_ends() -> None:
    # a smooth torque that ends far from where it started (like a digging run) has no
    # high-frequency content; an unwindowed periodogram of the mean-removed signal would
    # count the end-to-start jump as broadband power
    n, dt = 7001, 0.001
    t = np.arange(n) * dt
    x = 1.0e5 - 4.0e4 * np.sin(2 * np.pi * t / 14.0) + 5.0e3 * np.sin(2 * np.pi * 0.7 * t)
    naive = np.abs(np.fft.rfft(x - x.mean())) ** 2
    f = np.fft.rfftfreq(n, dt)
    assert naive[f > 20].sum() / naive[1:].sum() > 1e-5
    assert power_fraction_above(x, dt) < 1e-8


# -- model error E ----------------------------------------------------------------------------
def _moving_q(n: int) -> np.ndarray:
    t = np.arange(n) * DT
    return np.stack([0.1 + 0.2 * t, -0.6 - 0.5 * t, -1.2 + 0.7 * t], axis=1)


def test_model_error_is_gravity_mismatch(tmp_path: Path) -> None:
    # D0 = D, C0 = C, B0 = B, G0 = 0.9 G, no soil: E = 0.1 G(θ)
    cfg = RunConfig(preset='g').with_overrides({
        'controller.nominal_d': 1.0, 'controller.nominal_c': 1.0, 'controller.nominal_b': 1.0,
        'controller.nominal_g': 0.9, 'soil.form': 'none'})
    n = 300
    q = _moving_q(n)
    model = ExcavatorModel(cfg.machine)
    expected = 0.1 * np.array([model.gravity(row) for row in q])
    bag = synthetic_bag(tmp_path / 'b', n, cfg=cfg, q=q, qd=np.full((n, 3), 0.3),
                        qd_ref=np.full((n, 3), -0.2), qdd_ref=np.full((n, 3), 1.5),
                        e=np.full((n, 3), 0.01), switching=expected)
    run = load_run(bag)
    np.testing.assert_allclose(model_error(run), expected, rtol=1e-12, atol=1e-9)
    m = metrics(run)
    assert _joint(m, 'switching_E_corr') == pytest.approx([1.0, 1.0, 1.0], abs=1e-12)
    assert _joint(m, 'switching_E_rms_diff_Nm') == pytest.approx([0, 0, 0], abs=1e-8)
    assert _joint(m, 'E_rms_Nm') == pytest.approx(np.sqrt(np.mean(expected ** 2, axis=0)))


def test_model_error_is_soil_mismatch(tmp_path: Path) -> None:
    # exact nominal model, τ_L0 = 0.95 τ_L, plant soil_scale 1.2: E = 0.25 τ_L(θ, t)
    cfg = RunConfig(preset='soil').with_overrides({
        'controller.nominal_d': 1.0, 'controller.nominal_c': 1.0, 'controller.nominal_b': 1.0,
        'controller.nominal_g': 1.0, 'controller.nominal_soil': 0.95, 'plant.soil_scale': 1.2,
        'soil.form': 'paper'})
    n = 400
    q = _moving_q(n)
    t = np.arange(n) * DT
    s, task = cfg.soil, cfg.planner
    expected = []
    for i in range(n):
        tt = t[i]
        f = 1000.0 * np.polyval(s.coeffs_kn, tt)
        expected.append(paper_torque(cfg.machine, q[i], f * math.cos(s.delta),
                                     f * math.sin(s.delta), task.theta_dg, task.theta_b))
    expected = 0.25 * np.array(expected)
    run = load_run(synthetic_bag(tmp_path / 'b', n, cfg=cfg, q=q))
    np.testing.assert_allclose(model_error(run), expected, rtol=1e-9, atol=1e-6)


def test_ks_final_and_max(tmp_path: Path) -> None:
    n = 100
    ks = np.stack([np.linspace(0, 5, n), np.full(n, 3.0), np.r_[np.zeros(50), np.full(50, 9.0)]],
                  axis=1)
    ks[-1, 2] = 4.0
    m = metrics_for_bag(synthetic_bag(tmp_path / 'b', n, ks=ks))
    assert _joint(m, 'ks_final_Nm') == pytest.approx([5.0, 3.0, 4.0])
    assert _joint(m, 'ks_max_Nm') == pytest.approx([5.0, 3.0, 9.0])


# -- reading: topics, joints, alignment ------------------------------------------------
@pytest.mark.parametrize('topic', [itf.JOINT_STATES, itf.REFERENCE])
def test_missing_topic_is_named(tmp_path: Path, topic: str) -> None:
    bag = synthetic_bag(tmp_path / 'b', 10, omit=(topic,))
    with pytest.raises(BagError, match=f'topic /{topic} is missing'):
        load_run(bag)


def test_optional_topics_give_none(tmp_path: Path) -> None:
    bag = synthetic_bag(tmp_path / 'b', 50, omit=(itf.COMMANDS, itf.SLIDING, itf.GAINS))
    m = metrics_for_bag(bag)
    assert m['per_joint']['boom_joint']['torque_peak_Nm'] is None
    assert m['per_joint']['boom_joint']['switching_E_corr'] is None
    assert m['per_joint']['boom_joint']['ks_final_Nm'] is None


def test_missing_joint_is_named(tmp_path: Path) -> None:
    names = {itf.REFERENCE: ['boom_joint', 'stick_joint']}
    bag = synthetic_bag(tmp_path / 'b', 10, names=names)
    with pytest.raises(BagError, match=r"/controller/reference: joint\(s\) \['bucket_joint'\]"):
        load_run(bag)


def test_joints_matched_by_name(tmp_path: Path) -> None:
    n = 200
    q = _moving_q(n)
    e = np.tile([0.01, 0.02, 0.03], (n, 1))
    plain = load_run(synthetic_bag(tmp_path / 'a', n, q=q, e=e))
    rev = list(reversed(JOINTS))
    shuffled = load_run(synthetic_bag(tmp_path / 'b', n, q=q, e=e,
                                      names={itf.JOINT_STATES: rev, itf.GAINS: rev}))
    for f in ('q', 'qd', 'q_ref', 'ks'):
        np.testing.assert_array_equal(getattr(shuffled, f), getattr(plain, f))


def test_per_message_joint_order_slow_path(tmp_path: Path) -> None:
    """Messages whose joint order changes from one to the next are decoded one by one."""
    n = 20
    q = _moving_q(n)
    path = tmp_path / 'b'
    synthetic_bag(path, n, q=q, omit=(itf.JOINT_STATES,))
    # add joint states with alternating order to a second bag built the same way
    cfg = RunConfig(preset='synthetic')
    path2 = tmp_path / 'c'
    with bagio.BagWriter(path2) as bag:
        write_config(bag, cfg)
        for i in range(n):
            t = i * 1_000_000
            order = list(JOINTS) if i % 2 else list(reversed(JOINTS))
            idx = [list(JOINTS).index(x) for x in order]
            bag.write(itf.JOINT_STATES, t, rosmsg.joint_state(t, order, q[i][idx], q[i][idx] * 2,
                                                              q[i][idx] * 3))
            bag.write(itf.REFERENCE, t, rosmsg.joint_state(t, JOINTS, q[i], q[i], q[i]))
    run = load_run(path2)
    np.testing.assert_array_equal(run.q, q)
    np.testing.assert_array_equal(run.qd, 2 * q)


def test_wire_quirks_padding_garbage_and_stray_bytes(tmp_path: Path) -> None:
    """As recorded from rclpy: padding bytes are not zeroed, and a JointState with an empty
    sequence may carry 8 stray bytes at the end (rosbags alone rejects those)."""
    cfg = RunConfig(preset='synthetic')
    n = 40
    q = _moving_q(n)
    path = tmp_path / 'b'
    js_type = itf.TOPIC_TYPES[itf.JOINT_STATES]

    def wire(msg: Any, i: int) -> bytes:
        raw = bytearray(bagio.TYPESTORE.serialize_cdr(msg, js_type))
        raw[2:4] = b'\x00\x00'
        raw[17] = raw[39] = 0x72 if i % 2 else 0x31   # pad bytes after frame_id, 'boom_joint'
        return bytes(raw) + b'\x00' * 8
    with bagio.BagWriter(path) as bag:
        write_config(bag, cfg)
        for i in range(n):
            t = i * 1_000_000
            bag.write_raw(itf.JOINT_STATES, t, wire(rosmsg.joint_state(t, JOINTS, q[i], q[i]), i))
            bag.write_raw(itf.REFERENCE, t, wire(rosmsg.joint_state(t, JOINTS, q[i], q[i], q[i]),
                                                 i))
            bag.write_raw(itf.GAINS, t, wire(rosmsg.joint_state(t, JOINTS, q[i], None, q[i]), i))
    run = load_run(path)
    # decoded in one go, not message by message (padding and trailing bytes are not read)...
    raws = [wire(rosmsg.joint_state(i, JOINTS, q[i], q[i]), i) for i in range(n)]
    with pytest.MonkeyPatch.context() as m:
        m.setattr(codec, 'decode_joint_state', lambda b: pytest.fail('decoded one by one'))
        assert np.array_equal(codec.decode_joint_states(raws, JOINTS)[1][0], q)
    # ...with the same values as rosbags gives for the message proper
    np.testing.assert_array_equal(run.q, q)
    np.testing.assert_array_equal(run.ks, q)
    np.testing.assert_array_equal(run.tau_m, q)
    assert run.effort is None


def test_states_aligned_by_stamp_not_order(tmp_path: Path) -> None:
    """A reference missing for one state drops that state; others stay matched by stamp."""
    cfg = RunConfig(preset='synthetic')
    n = 30
    q = _moving_q(n)
    path = tmp_path / 'b'
    with bagio.BagWriter(path) as bag:
        write_config(bag, cfg)
        for i in range(n):
            t = i * 1_000_000
            bag.write(itf.JOINT_STATES, t, rosmsg.joint_state(t, JOINTS, q[i], q[i], q[i]))
            if i != 7:
                # log time deliberately unrelated to the stamp
                bag.write(itf.REFERENCE, 10**9 - t,
                          rosmsg.joint_state(t, JOINTS, q[i] + 0.01, q[i], q[i]))
    run = load_run(path)
    assert len(run) == n - 1 and 7_000_000 not in run.t_ns
    np.testing.assert_allclose(run.q_ref - run.q, 0.01, atol=1e-12)
    assert any('dropped' in x for x in run.notes)


def test_commands_aligned_by_log_time_when_counts_differ(tmp_path: Path) -> None:
    n = 50
    tau = np.arange(n * 3, dtype=float).reshape(n, 3)
    run = load_run(synthetic_bag(tmp_path / 'b', n, tau=tau, drop_commands=2))
    assert run.tau_alignment == 'log_time'
    assert np.isnan(run.tau[:2]).all()
    np.testing.assert_array_equal(run.tau[2:], tau[2:])


# -- a real offline run ---------------------------------------------------------------------------
@pytest.fixture(scope='module')
def offline_bag(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Any, RunConfig]:
    from excavator_control.core.params import load_preset
    cfg = load_preset('paper_smc', {'loop.duration': 1.0})
    log, plan = simulate(cfg)
    bag = tmp_path_factory.mktemp('offline') / 'bag'
    write_bag(bag, cfg, log, plan)
    return bag, log, cfg


def test_offline_bag_reads_back_exactly(offline_bag: tuple[Path, Any, RunConfig]) -> None:
    bag, log, cfg = offline_bag
    run = load_run(bag)
    assert run.joints == log.joints
    assert dataclasses.replace(run.cfg, preset=cfg.preset) == cfg   # the topics name no preset
    assert run.config_source == '/controller/config' and run.plant_source == '/plant/config'
    assert run.trajectory_topic == '/controller/joint_trajectory' and run.namespace == '/'
    for f in ('t_ns', 'q', 'qd', 'effort', 'tau', 'q_ref', 'qd_ref', 'qdd_ref', 's', 'integral',
              'switching', 'ks', 'tau_m', 'soil'):
        np.testing.assert_array_equal(getattr(run, f), getattr(log, f), err_msg=f)
    assert run.tau_alignment == 'answer'              # each answer names its state
    assert run.trajectory is not None and run.trajectory.positions.shape[1] == 3
    m = metrics(run, settle=0.5)
    e = log.q_ref - log.q
    assert _joint(m, 'rms_error_rad') == pytest.approx(np.sqrt(np.mean(e ** 2, axis=0)))
    assert _joint(m, 'ks_final_Nm') == pytest.approx(list(cfg.controller.ks))


def test_bag_scan_of_a_growing_recording_equals_load_run(
        offline_bag: tuple[Path, Any, RunConfig], tmp_path: Path) -> None:
    """BagScan reads each closed split once, never the open one, and ends with load_run's Run."""
    from rosbags.highlevel import AnyReader

    from excavator_control.messages.bagtools import SplitBagWriter
    src, _, _ = offline_bag
    with AnyReader([src], default_typestore=bagio.TYPESTORE) as reader:
        msgs = [(c.topic, t, bytes(d)) for c, t, d in reader.messages()]
    bag = tmp_path / 'bag'
    writer = SplitBagWriter(bag, split_duration=0.25, wall_clock=lambda: 0.0)
    scan = BagScan(bag)
    assert scan.poll() == 0                          # nothing closed yet: no metadata.yaml
    polled = []
    for k, (topic, t, data) in enumerate(msgs):
        writer.write_raw(topic, t, data)
        if k % 100:            # a poll every 100 messages: several in each split of 0.25 s
            continue
        if scan.poll():
            polled.append(len(writer.files))
        assert scan.messages == sum(f.message_count for f in writer.files)
    writer.close()
    assert polled == list(range(1, len(polled) + 1)) and len(polled) >= 3   # once per split
    run, ref = scan.load(), load_run(bag)
    assert scan.messages == len(msgs)
    for f in ('t_ns', 'q', 'qd', 'effort', 'tau', 'q_ref', 'qd_ref', 'qdd_ref', 's', 'integral',
              'switching', 'ks', 'tau_m', 'soil'):
        np.testing.assert_array_equal(getattr(run, f), getattr(ref, f), err_msg=f)
    assert metrics(run) == metrics(ref)


def test_bag_scan_refuses_a_compressed_bag(tmp_path: Path) -> None:
    (tmp_path / 'metadata.yaml').write_text(
        'rosbag2_bagfile_information:\n  compression_mode: FILE\n'
        '  relative_file_paths: [x.mcap.zstd]\n')
    with pytest.raises(BagError, match='compressed .*load_run'):
        BagScan(tmp_path).poll()


def test_run_directory_resolves_to_its_bag(offline_bag: tuple[Path, Any, RunConfig]) -> None:
    bag, _, _ = offline_bag
    assert load_run(bag.parent).path == bag


@pytest.mark.slow
def test_report_and_cli(offline_bag: tuple[Path, Any, RunConfig], tmp_path: Path,
                        capsys: pytest.CaptureFixture[str]) -> None:
    bag, _, _ = offline_bag
    other = synthetic_bag(tmp_path / 'syn', 1001, q=_moving_q(1001),
                          e=np.full((1001, 3), 0.001))
    md = report([bag, other], tmp_path / 'rep', labels=['SMC', 'synthetic'])
    text = md.read_text()
    assert '| | SMC | synthetic |' in text
    pngs = sorted(p.name for p in (tmp_path / 'rep').glob('*.png'))
    assert pngs == sorted(['fig06_desired.png', 'fig09_tracking.png', 'fig10_errors.png',
                           'fig11_torques.png', 'fig12_E_boom.png', 'fig13_E_stick.png',
                           'fig14_E_bucket.png', 'ks.png', 'tip_path.png'])
    for p in pngs:
        assert f'({p})' in text and (tmp_path / 'rep' / p).stat().st_size > 10_000
    # --json prints one object for one bag
    assert cli_main(['analyze', str(bag), '--json', '--settle', '0.5']) == 0
    out = json.loads(capsys.readouterr().out)
    assert out['settle_s'] == 0.5 and out['law'] == 'smc'
    # table output, and a label count mismatch is a clear error
    assert cli_main(['analyze', str(bag), str(other)]) == 0
    assert 'RMS error [mrad]' in capsys.readouterr().out
    assert cli_main(['analyze', str(bag), '--labels', 'a,b']) == 2
    assert 'expected 1 non-empty' in capsys.readouterr().err


def test_cli_reports_a_missing_topic(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bag = synthetic_bag(tmp_path / 'b', 10, omit=(itf.REFERENCE,))
    assert cli_main(['analyze', str(bag)]) == 2
    assert '/controller/reference is missing' in capsys.readouterr().err


def test_hold_output_is_not_paired_with_states(tmp_path: Path) -> None:
    from excavator_control.analysis.reader import load_run
    from excavator_control.messages.bagio import BagWriter
    n = 200
    tau = np.tile([1.0, 2.0, 3.0], (n, 1)) + np.arange(n)[:, None]
    bag = synthetic_bag(tmp_path / 'b', n, tau=tau)
    run = load_run(bag)
    assert run.tau_alignment == 'index'
    # append HOLD outputs (labelled commands that answer no state) to a copy of the bag
    f64 = 'std_msgs/msg/Float64MultiArray'
    data = rosmsg.serialize(rosmsg.float64_array([9e9, 9e9, 9e9], itf.HOLD_LABEL), f64)
    assert codec.is_hold_output(data)
    assert not codec.is_hold_output(rosmsg.serialize(rosmsg.float64_array([1.0, 2.0, 3.0]), f64))
    from rosbags.highlevel import AnyReader
    out = tmp_path / 'with_hold'
    with AnyReader([bag]) as reader, BagWriter(out) as w:
        for conn, t, raw in reader.messages():
            if conn.topic in w._conns:
                w.write_raw(conn.topic, t, bytes(raw))
            if conn.topic == itf.resolve(itf.COMMANDS) and t in (50_000_000, 150_000_000):
                w.write_raw(itf.COMMANDS, t + 1, data)
    held = load_run(out)
    assert held.tau_alignment == 'index'
    assert np.array_equal(held.tau, run.tau)
    assert any('HOLD outputs' in x for x in held.notes)


# -- machine runs: missing start, gaps, the plan's start, E with and without plant truth ----
T0_NS = 1_734_000_000 * itf.NS_PER_S + 123_456_000      # a machine's clock
H_NS = 2_000_000                                         # loop.period 2 ms


def _machine_cfg(**sets: Any) -> RunConfig:
    return RunConfig(preset='machine').with_overrides({'loop.period': 0.002,
                                                       'loop.duration': 2.0, **sets})


def _machine_states() -> np.ndarray:
    """States k of a 2 s run at 2 ms (k = 0..1000): 0-199, 500-549 and 901-1000 not
    analysed; 150-199 are recorded but not answered."""
    k = np.arange(1001)
    return k[(k >= 150) & ~((k >= 500) & (k < 550)) & (k <= 900)]


def _machine_bag(path: Path, **kw: Any) -> tuple[Path, np.ndarray]:
    k = _machine_states()
    e = np.zeros((len(k), 3))
    e[k < 550] = [0.05, -0.05, 0.05]
    e[(k >= 550) & (k < 700)] = [0.02, -0.02, 0.02]
    e[k >= 700] = [0.001, -0.001, 0.001]
    unanswered = tuple(int(i) for i in np.flatnonzero(k < 200))
    bag = synthetic_bag(path, len(k), cfg=kw.pop('cfg', _machine_cfg()), e=e,
                        t_ns=T0_NS + k * H_NS, plan_start_ns=T0_NS, unanswered=unanswered,
                        **kw)
    return bag, k


def test_missing_start_and_gap_counted_with_ranges(tmp_path: Path,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    bag, _ = _machine_bag(tmp_path / 'b')
    assert cli_main(['analyze', str(bag), '--json']) == 0
    m = json.loads(capsys.readouterr().out)
    st = m['states']
    t0 = T0_NS / itf.NS_PER_S
    assert st['plan_start_source'] == 'trajectory'
    assert st['plan_start_s'] == pytest.approx(t0, abs=1e-6)
    assert st['expected'] == 1001 and st['period_s'] == 0.002
    assert (st['recorded'], st['answered'], st['analysed'], st['analysed_in_run']) == (
        701, 651, 651, 651)
    assert st['missing'] == 350 and st['fraction_analysed'] == pytest.approx(651 / 1001)
    start = st['missing_at_start']
    assert start['missing'] == 200 and (start['recorded'], start['answered']) == (50, 0)
    assert (start['first_s'], start['last_s']) == pytest.approx((t0, t0 + 0.398), abs=1e-6)
    gaps = st['gaps']
    assert (gaps['count'], gaps['missing']) == (1, 50)
    (g,) = gaps['ranges']
    assert g['missing'] == 50 and (g['recorded'], g['answered']) == (0, 0)
    assert (g['first_s'], g['last_s']) == pytest.approx((t0 + 1.0, t0 + 1.098), abs=1e-6)
    end = st['missing_at_end']
    assert end['missing'] == 100
    assert (end['first_s'], end['last_s']) == pytest.approx((t0 + 1.802, t0 + 2.0), abs=1e-6)
    assert (st['before_run'], st['after_run'], st['hold_outputs']) == (0, 0, 0)
    assert m['run_length_s'] == 2.0 and m['n_states'] == 651
    assert m['duration_s'] == pytest.approx(1.4)                  # states 200 .. 900
    # "after settling" (1 s) counts from the plan's start: states 550..900, of which
    # 550..699 have e = 0.02 (from the first recorded state it would be 700.. only: 0.001)
    assert m['settle_from_s'] == pytest.approx(t0, abs=1e-6)
    rms = math.sqrt((150 * 0.02 ** 2 + 201 * 0.001 ** 2) / 351)
    assert _joint(m, 'rms_error_settled_rad') == pytest.approx([rms] * 3, rel=1e-9)
    assert _joint(m, 'max_error_settled_rad') == pytest.approx([0.02] * 3, rel=1e-9)
    # the text table says it too, every count and range
    assert cli_main(['analyze', str(bag)]) == 0
    text = capsys.readouterr().out
    assert 'analysed 651 of the 1001 expected states (65.0 %; run t = 0–2.000 s' in text
    assert 'missing at the start: 200 (t = 0.000–0.398 s) [50 on /joint_states]' in text
    assert '1 gap(s) inside the run, 50 states in all: 50 (t = 1.000–1.098 s)' in text
    assert 'missing at the end (the recording covers less than the run): 100' in text
    # figures: the run's time (from its start), lines broken at the gap
    from excavator_control.analysis.coverage import run_time
    from excavator_control.analysis.figures import _gapped
    run = load_run(bag)
    assert run_time(run)[0] == pytest.approx(0.4) and run_time(run)[-1] == pytest.approx(1.8)
    tg, yg = _gapped(run, run.q[:, 0])
    assert len(tg) == len(run) + 1 and np.isnan(yg[300]) and tg[299:302:2] == pytest.approx(
        [0.998, 1.1])


def test_report_lists_every_gap(tmp_path: Path) -> None:
    from excavator_control.analysis.coverage import coverage_lines
    from excavator_control.analysis.report import markdown
    k = np.arange(1001)
    keep = k[k % 40 != 20]                     # 25 gaps of one state each
    bag = synthetic_bag(tmp_path / 'b', len(keep), cfg=_machine_cfg(),
                        t_ns=T0_NS + keep * H_NS, plan_start_ns=T0_NS)
    m = metrics_for_bag(bag)
    assert (m['states']['gaps']['count'], m['states']['gaps']['missing']) == (25, 25)
    assert len(m['states']['gaps']['ranges']) == 25
    assert m['states']['missing_at_start'] is None and m['states']['missing_at_end'] is None
    lines = coverage_lines(m['states'], max_ranges=10)
    assert any('25 gap(s) inside the run, 25 states in all' in x
               and x.endswith('and 15 more (all in the JSON)') for x in lines)
    md = markdown([m], [])
    assert '| 976 / 1001 |' in md and '25 gap(s) inside the run' in md


def test_plan_stamped_outside_the_states_falls_back_to_the_first_state(tmp_path: Path) -> None:
    # a plan stamped 0 (planner.start_time) while the states carry the machine's clock
    k = np.arange(300, 1001)
    bag = synthetic_bag(tmp_path / 'b', len(k), cfg=_machine_cfg(), t_ns=T0_NS + k * H_NS,
                        plan_start_ns=0)
    st = metrics_for_bag(bag)['states']
    assert st['plan_start_source'] == 'first state'
    assert st['origin_s'] == pytest.approx((T0_NS + 300 * H_NS) / itf.NS_PER_S, abs=1e-6)
    assert st['missing_at_start'] is None and st['missing_at_end']['missing'] == 300
    assert any('outside the analysed states' in x for x in st['notes'])


def test_period_mismatch_is_noted(tmp_path: Path) -> None:
    # states every 2 ms, loop.period 1 ms: every step is a gap, and the note says why
    k = np.arange(0, 2001, 2)
    cfg = _machine_cfg(**{'loop.period': 0.001})
    st = metrics_for_bag(synthetic_bag(tmp_path / 'b', len(k), cfg=cfg,
                                       t_ns=T0_NS + k * 1_000_000, plan_start_ns=T0_NS))['states']
    assert st['expected'] == 2001 and st['gaps']['count'] == 1000
    assert any('2 ms apart (median), loop.period is 1 ms' in x for x in st['notes'])


def _soil_cfg(form: str = 'paper') -> RunConfig:
    return RunConfig(preset='soil').with_overrides({
        'controller.nominal_d': 1.0, 'controller.nominal_c': 1.0, 'controller.nominal_b': 1.0,
        'controller.nominal_g': 1.0, 'controller.nominal_soil': 0.95, 'plant.soil_scale': 1.2,
        'soil.form': form, 'loop.period': 0.002, 'loop.duration': 2.0})


def _schedule(cfg: RunConfig, t: np.ndarray) -> np.ndarray:
    """(F, Ft, Fn) [N] of the soil schedule, from the printed polynomial (independent)."""
    s = cfg.soil
    tau = t - s.start_time
    f = np.where((tau >= 0) & (tau <= s.duration), 1000.0 * np.polyval(s.coeffs_kn, tau), 0.0)
    return np.stack([f, f * math.cos(s.delta), f * math.sin(s.delta)], axis=1)


def test_bag_without_soil_force_labels_E_an_estimate(tmp_path: Path) -> None:
    from excavator_control.analysis.figures import fig_compensation
    from excavator_control.analysis.report import markdown
    cfg = _soil_cfg()
    bag, k = _machine_bag(tmp_path / 'b', cfg=cfg, q=_moving_q(len(_machine_states())))
    run = load_run(bag)
    assert run.soil is None
    m = metrics(run)
    assert m['E_source'] == 'model estimate'
    assert 'model-based estimate (no plant truth in the bag)' in m['E_note']
    # the estimate: the configured soil schedule in the run's time (from the plan's start)
    t = (run.t_ns - T0_NS) / itf.NS_PER_S
    sched = 0.25 * np.array([paper_torque(cfg.machine, q, f[1], f[2], cfg.planner.theta_dg,
                                          cfg.planner.theta_b)
                             for q, f in zip(run.q, _schedule(cfg, t))])
    assert np.abs(sched).max() > 1e3
    np.testing.assert_allclose(model_error(run), sched, rtol=1e-9, atol=1e-6)
    md = markdown([m], [])
    assert 'E is a model-based estimate (no plant truth in the bag)' in md
    assert '| model-based estimate (no plant truth in the bag) |' in md
    svg = fig_compensation([run], 0, tmp_path / 'e.svg', 12).read_text()
    assert 'model error E: model-based estimate (no plant truth in the bag)' in svg
    assert 'true model error' not in svg


def test_recorded_soil_force_is_used_for_E(tmp_path: Path) -> None:
    """The plant's soil force started 0.47 s after the schedule: E's soil part is the recorded
    force's torque minus the controller's nominal (scheduled) one, not the schedule's."""
    from excavator_control.analysis.figures import fig_compensation
    cfg = _soil_cfg()
    n = 1001
    q = _moving_q(n)
    t = np.arange(n) * 0.002
    soil = 1.2 * _schedule(cfg, t - 0.47)
    soil[[10, 600]] = np.nan                             # two states without a soil message
    recorded = soil.copy()
    recorded[700] = [np.inf, 1.0, 2.0]                   # and one that is not a force
    soil[700] = np.nan
    bag = synthetic_bag(tmp_path / 'b', n, cfg=cfg, q=q, t_ns=np.arange(n) * H_NS,
                        soil=recorded)
    run = load_run(bag)
    m = metrics(run)
    assert m['E_source'] == 'recorded soil force'
    assert any('1 /plant/soil_force message(s) with non-finite values not used' in x
               for x in m['notes'])
    dg, tb = cfg.planner.theta_dg, cfg.planner.theta_b
    nominal = _schedule(cfg, t)
    expected = np.array([np.subtract(paper_torque(cfg.machine, q[i], soil[i, 1], soil[i, 2],
                                                  dg, tb),
                                     0.95 * np.array(paper_torque(cfg.machine, q[i],
                                                                  nominal[i, 1], nominal[i, 2],
                                                                  dg, tb)))
                         for i in range(n)])
    E = model_error(run)
    assert np.isnan(E[[10, 600, 700]]).all()
    ok = np.isfinite(soil[:, 0])
    np.testing.assert_allclose(E[ok], expected[ok], rtol=1e-9, atol=1e-6)
    # the schedule would be far off (the test can fail)
    estimate = 0.25 * np.array([paper_torque(cfg.machine, q[i], nominal[i, 1], nominal[i, 2],
                                             dg, tb) for i in range(n)])
    assert np.sqrt(np.mean((estimate[ok] - expected[ok]) ** 2)) > 1000.0
    assert _joint(m, 'E_rms_Nm') == pytest.approx(np.sqrt(np.mean(expected[ok] ** 2, axis=0)),
                                                  rel=1e-9)
    assert any('E unknown at 3 state(s)' in x for x in m['notes'])
    svg = fig_compensation([run], 0, tmp_path / 'e.svg', 12).read_text()
    assert 'true model error E (recorded soil force' in svg and 'estimate' not in svg


def test_recorded_soil_force_jacobian_form_equals_the_plants_arithmetic(tmp_path: Path) -> None:
    # the recorded force is the schedule (x soil_scale): E equals the schedule's E
    from excavator_control.core.controller import soil_load
    cfg = _soil_cfg('jacobian')
    n = 500
    q = _moving_q(n)
    t = np.arange(n) * 0.002
    plant = soil_load(cfg.machine, cfg.soil, cfg.planner, cfg.plant.soil_scale)
    soil = np.array([plant.components(x) for x in t])
    with_soil = load_run(synthetic_bag(tmp_path / 'a', n, cfg=cfg, q=q, soil=soil,
                                       t_ns=np.arange(n) * H_NS))
    without = load_run(synthetic_bag(tmp_path / 'b', n, cfg=cfg, q=q, t_ns=np.arange(n) * H_NS))
    tl = plant.torques(q.T, t).T
    assert np.abs(tl).max() > 1e3
    np.testing.assert_allclose(model_error(with_soil), model_error(without), rtol=1e-9,
                               atol=1e-6)
    np.testing.assert_allclose(model_error(with_soil), tl - 0.95 / 1.2 * tl, rtol=1e-9,
                               atol=1e-6)


def test_model_error_uses_the_plants_masses(tmp_path: Path) -> None:
    # exact nominal model of `machine`, plant boom 10 % heavier, no soil: E = G_true − G
    cfg = RunConfig(preset='m').with_overrides({
        'controller.nominal_d': 1.0, 'controller.nominal_c': 1.0, 'controller.nominal_b': 1.0,
        'controller.nominal_g': 1.0, 'soil.form': 'none', 'plant.mass_scale': [1.1, 1.0, 1.0]})
    n = 50
    q = _moving_q(n)
    heavy = ExcavatorModel(cfg.machine.replace(m_boom=1.1 * cfg.machine.m_boom))
    model = ExcavatorModel(cfg.machine)
    expected = np.array([np.subtract(heavy.gravity(x), model.gravity(x)) for x in q])
    assert np.abs(expected).max() > 100.0
    run = load_run(synthetic_bag(tmp_path / 'b', n, cfg=cfg, q=q))
    np.testing.assert_allclose(model_error(run), expected, rtol=1e-9, atol=1e-6)


def test_a_long_series_is_drawn_as_the_envelope_of_its_bins_and_keeps_its_gaps():
    """figures.envelope against the bins' least and greatest values computed one by one;
    a NaN (a gap) breaks the line after its bin; a short series is left as it is."""
    from excavator_control.analysis.figures import envelope
    rng = np.random.default_rng(5)
    n, most = 10_007, 1000
    t = np.arange(n) * 1e-3
    y = np.cumsum(rng.normal(size=(n, 2)), axis=0)
    y[4321, 1] = np.nan
    out_t, out_y = envelope(t, y, most)
    k = -(-n // (most // 2))
    bins = [slice(a, min(a + k, n)) for a in range(0, n, k)]
    want_t, want_y = [], []
    for b in bins:
        want_t += [t[b].min(), t[b].max()]
        want_y += [np.nanmin(y[b], axis=0), np.nanmax(y[b], axis=0)]
        if np.isnan(y[b]).any():
            want_t.append(np.nan)
            want_y.append([np.nan, np.nan])
    assert len(out_t) <= most + 1
    np.testing.assert_array_equal(out_t, want_t)
    np.testing.assert_array_equal(out_y, np.array(want_y))
    one_t, one_y = envelope(t, y[:, 0], most)       # 1-D: as its column alone
    col_t, col_y = envelope(t, y[:, :1], most)
    np.testing.assert_array_equal(one_t, col_t)
    np.testing.assert_array_equal(one_y, col_y[:, 0])
    assert not np.isnan(one_y).any()
    short = y[:most]
    assert envelope(t[:most], short, most)[1] is short


@pytest.mark.parametrize('block', [7, 64])
def test_a_bag_read_in_blocks_is_the_bag_read_at_once(tmp_path: Path, monkeypatch, block) -> None:
    """The per-step streams decoded block by block as they are read (a long bag's memory)
    give the arrays one decode gives, bit for bit and in C order: blocks of one layout,
    blocks whose joint order differs from the last one's, and log times out of file order."""
    from excavator_control.analysis import streams
    n = 300
    q = _moving_q(n)
    e = np.tile([0.01, 0.02, 0.03], (n, 1))
    rev = list(reversed(JOINTS))
    plain = synthetic_bag(tmp_path / 'a', n, q=q, e=e, soil=np.tile([1.0, 2.0, 3.0], (n, 1)))
    mixed = synthetic_bag(tmp_path / 'b', n, q=q, e=e, names={itf.JOINT_STATES: rev})
    once = {b: load_run(b) for b in (plain, mixed)}
    monkeypatch.setattr(streams, 'BLOCK', block)
    fields = ('t_ns', 'q', 'qd', 'effort', 'tau', 'q_ref', 'qd_ref', 'qdd_ref', 's',
              'integral', 'switching', 'ks', 'tau_m', 'soil')
    for bag, whole in once.items():
        blocks = load_run(bag)
        for f in fields:
            a, b = getattr(whole, f), getattr(blocks, f)
            assert (a is None) == (b is None), f
            if a is not None:
                np.testing.assert_array_equal(b, a, err_msg=f)
                assert b.flags['C_CONTIGUOUS'], f
        assert blocks.notes == whole.notes
    # a stream whose log times are not in file order: its rows are put in log-time order
    path = tmp_path / 'c'
    cfg = RunConfig(preset='synthetic')
    with bagio.BagWriter(path) as bag:
        write_config(bag, cfg)
        for i in range(n):
            t = i * 1_000_000
            log = t if i % 10 else t + 5_500_000          # every tenth logged late
            bag.write(itf.JOINT_STATES, log, rosmsg.joint_state(t, JOINTS, q[i], q[i], q[i]))
            bag.write(itf.REFERENCE, t, rosmsg.joint_state(t, JOINTS, q[i], q[i], q[i]))
    late = load_run(path)
    monkeypatch.setattr(streams, 'BLOCK', 10 ** 6)
    at_once = load_run(path)
    np.testing.assert_array_equal(late.t_ns, at_once.t_ns)
    np.testing.assert_array_equal(late.q, at_once.q)
