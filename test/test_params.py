"""Parameters: the paper presets (Section 5), validation messages, YAML round trips."""
from __future__ import annotations

import dataclasses
import math
import re
import time
from pathlib import Path
from typing import Any, Callable

import pytest
import yaml
from rosfixtures import collector, procs  # noqa: F401 - fixtures of the node tests

from excavator_control.core.params import (JOINTS, NODE_DECLARES, NODE_SECTIONS, SECTIONS,
                                           TORQUE_LIMIT, ControllerParams, LoopParams,
                                           MachineParams, ParameterError, PlantParams, RunConfig,
                                           SoilParams, TaskParams, load_preset,
                                           overrides_from_ros_yaml, parse_set)

PAPER_MACHINE = dict(a1=0.05, a2=5.16, a3=2.59, a4=1.33, r2=2.71, r3=0.64, r4=0.65,
                     alpha2=0.2566, alpha3=0.3316, alpha4=0.3944, m_boom=1566.0,
                     m_stick=735.0, m_bucket=432.0, i_boom=14250.6, i_stick=727.7,
                     i_bucket=224.6, g=9.8)


# -- presets = Section 5 ----------------------------------------------------------------------
@pytest.mark.parametrize('name, law', [('paper_smc', 'smc'), ('paper_asmc', 'asmc')])
def test_paper_presets(name: str, law: str) -> None:
    cfg = load_preset(name)
    assert cfg.preset == name
    c = cfg.controller
    assert c.law == law
    assert c.joints == JOINTS
    assert c.lambda_ == (5.0, 5.0, 5.0)
    assert c.kp == (100.0, 100.0, 100.0) and c.ki == (100.0, 100.0, 100.0)
    assert c.ks == (20000.0, 1500.0, 1200.0)
    assert c.gamma == (1.5e6, 1e5, 1e5)
    assert c.ks0 == (0.0, 0.0, 0.0)
    assert c.sigmoid_slope == 1.0 and c.leakage == 0.0
    assert (c.nominal_d, c.nominal_c, c.nominal_g, c.nominal_soil) == (0.9, 0.9, 0.9, 0.95)
    assert c.nominal_b == 0.0
    assert c.ks_max == (math.inf,) * 3 and c.integral_limit == (math.inf,) * 3
    assert c.torque_limit == TORQUE_LIMIT == (500e3, 250e3, 150e3)
    assert cfg.plant.initial_position == (0.1, -0.6, -1.2)
    assert cfg.plant.initial_velocity == (0.0, 0.0, 0.0)
    assert cfg.plant.soil_scale == 1.0
    assert cfg.loop.period == 0.001
    s = cfg.soil
    assert s.form == 'paper' and s.delta == 0.1 and s.duration == 6.0 and s.start_time == 0.0
    assert s.coeffs_kn == (1.2752e-2, -6.2159e-1, 7.0881, -30.5077, 46.3161, -1.8052)
    t = cfg.planner
    assert (t.start_x, t.start_z, t.end_x, t.end_z, t.slope) == (7.3, -1.74, 4.3, -1.74, 0.0)
    assert t.theta_dg == math.pi / 6 and t.theta_b == 0.925 and t.duration == 6.0
    assert t.fit_order == 5
    for k, v in PAPER_MACHINE.items():
        assert getattr(cfg.machine, k) == v, k
    assert (cfg.machine.b_boom, cfg.machine.b_stick, cfg.machine.b_bucket) == (0.0, 0.0, 0.0)


def test_presets_differ_only_in_law() -> None:
    a, b = load_preset('paper_smc').to_dict(), load_preset('paper_asmc').to_dict()
    diff = {(s, k) for s in a for k in a[s] if a[s][k] != b[s][k]}
    assert diff == {('controller', 'law')}


def test_unknown_preset() -> None:
    with pytest.raises(ParameterError,
                       match=r"unknown preset 'no_such_preset'; known presets: \[.*'paper_asmc'"):
        load_preset('no_such_preset')


def test_preset_with_overrides() -> None:
    cfg = load_preset('paper_smc', {'controller.kp': [1, 2, 3], 'plant.substeps': 2})
    assert cfg.controller.kp == (1.0, 2.0, 3.0) and cfg.plant.substeps == 2
    assert cfg.controller.law == 'smc'


# -- validation -------------------------------------------------------------------------------
BAD: list[tuple[str, Callable[[], Any], str]] = [
    ('negative mass', lambda: MachineParams(m_boom=-1.0),
     r'^machine\.m_boom: must be > 0\.0, got -1\.0$'),
    ('zero length', lambda: MachineParams(a3=0.0), r'^machine\.a3: must be > 0\.0'),
    ('negative friction', lambda: MachineParams(b_stick=-0.1), r'^machine\.b_stick: must be >= 0'),
    ('NaN', lambda: MachineParams(i_boom=math.nan), r'^machine\.i_boom: must be finite, got nan'),
    ('inf', lambda: SoilParams(delta=math.inf), r'^soil\.delta: must be finite'),
    ('NaN in list', lambda: ControllerParams(kp=[1.0, math.nan, 1.0]),
     r'^controller\.kp\[1\]: must be finite'),
    ('negative in list', lambda: ControllerParams(gamma=[1.0, 1.0, -5.0]),
     r'^controller\.gamma\[2\]: must be >= 0\.0, got -5\.0'),
    ('wrong list length', lambda: ControllerParams(kp=[1.0, 2.0]),
     r'^controller\.kp: expected 3 values \(one per joint\), got 2$'),
    ('list too long', lambda: PlantParams(initial_position=[0.0] * 4),
     r'^plant\.initial_position: expected 3 values'),
    ('scalar for list', lambda: ControllerParams(ks=5.0),
     r'^controller\.ks: expected a list of 3 values, got 5\.0'),
    ('string for list', lambda: ControllerParams(ks='abc'),
     r"^controller\.ks: expected a list of 3 values, got 'abc'"),
    ('string for float', lambda: MachineParams(a2='5.16'),
     r"^machine\.a2: expected a number, got str '5\.16'$"),
    ('bool for float', lambda: MachineParams(g=True),
     r'^machine\.g: expected a number, got bool True$'),
    ('bool in list', lambda: ControllerParams(kp=[1.0, False, 1.0]),
     r'^controller\.kp\[1\]: expected a number, got bool False'),
    ('float for int', lambda: PlantParams(substeps=1.5),
     r'^plant\.substeps: expected an integer, got 1\.5$'),
    ('int out of range', lambda: PlantParams(substeps=0), r'^plant\.substeps: must be >= 1'),
    ('above hi', lambda: MachineParams(alpha2=4.0), r'^machine\.alpha2: must be <= 3\.14159'),
    ('string for bool-less str', lambda: LoopParams(mode=3),
     r'^loop\.mode: expected a string, got 3$'),
    ('unknown choice', lambda: SoilParams(form='clay'),
     r"^soil\.form: must be one of \['paper', 'jacobian', 'none'\], got 'clay'$"),
    ('unknown law', lambda: ControllerParams(law='pid'),
     r"^controller\.law: must be one of \['smc', 'asmc'\], got 'pid'$"),
    ('unknown name', lambda: MachineParams.from_dict({'mass': 1.0}),
     r"^machine: unknown parameter\(s\) \['mass'\]; known: \['a1', "),
    ('unknown name override', lambda: RunConfig().with_overrides({'controller.kpp': [1, 1, 1]}),
     r"^controller: unknown parameter\(s\) \['kpp'\]"),
    ('unknown section', lambda: RunConfig().with_overrides({'ctrl.kp': [1, 1, 1]}),
     r"^'ctrl\.kp': expected section\.name with section one of \['machine', "),
    ('no name', lambda: RunConfig().with_overrides({'controller': 1}),
     r"^'controller': expected section\.name"),
    ('line not on slope', lambda: TaskParams(slope=0.5),
     r'^planner: the line \(7\.3, -1\.74\) -> \(4\.3, -1\.74\) has slope -?0, '
     r'but slope k = 0\.5$'),
    ('degenerate line', lambda: TaskParams(end_x=7.3),
     r'^planner: start and end point are the same'),
    ('accel+decel > duration', lambda: TaskParams(accel_time=3.5, decel_time=3.0),
     r'^planner: accel_time \+ decel_time = 6\.5 s exceeds duration 6\.0 s$'),
    ('joint names not strings', lambda: ControllerParams(joints=[1, 2, 3]),
     r'^controller\.joints: expected strings'),
]


@pytest.mark.parametrize('make, pattern', [b[1:] for b in BAD], ids=[b[0] for b in BAD])
def test_parameter_errors(make: Callable[[], Any], pattern: str) -> None:
    with pytest.raises(ParameterError, match=pattern):
        make()


def test_parameter_error_is_value_error() -> None:
    assert issubclass(ParameterError, ValueError)


def test_coercion() -> None:
    m = MachineParams(a2=5)                         # int for float is fine
    assert isinstance(m.a2, float) and m.a2 == 5.0
    sub = PlantParams(substeps=3.0).substeps
    assert sub == 3 and isinstance(sub, int)
    assert ControllerParams(kp=[1, 2, 3]).kp == (1.0, 2.0, 3.0)
    assert ControllerParams(ks_max=[math.inf, 1.0, 2.0]).ks_max[0] == math.inf
    assert TaskParams(accel_time=3.0, decel_time=3.0).accel_time == 3.0   # = duration is fine


def test_frozen() -> None:
    with pytest.raises(dataclasses.FrozenInstanceError):
        MachineParams().a2 = 1.0  # type: ignore[misc]


def test_replace_validates() -> None:
    m = MachineParams().replace(m_boom=2000.0)
    assert m.m_boom == 2000.0 and m.m_stick == 735.0
    with pytest.raises(ParameterError, match=r'^machine\.m_stick: must be > 0'):
        m.replace(m_stick=0.0)


# -- with_overrides: all or none -------------------------------------------------------------
def test_with_overrides_all_or_none() -> None:
    cfg = load_preset('paper_asmc')
    before = cfg.to_dict()
    with pytest.raises(ParameterError, match=r'^machine\.m_boom: must be > 0'):
        cfg.with_overrides({'controller.kp': [1, 2, 3], 'plant.substeps': 4,
                            'machine.m_boom': -1.0})
    assert cfg.to_dict() == before
    # and a good set is applied as a whole
    new = cfg.with_overrides({'controller.kp': [1, 2, 3], 'plant.substeps': 4})
    assert new.controller.kp == (1.0, 2.0, 3.0) and new.plant.substeps == 4
    assert cfg.controller.kp == (100.0, 100.0, 100.0)


def test_with_overrides_checks_cross_fields_together() -> None:
    """A sloped line needs end_z and slope changed together: each alone is rejected."""
    cfg = RunConfig()
    with pytest.raises(ParameterError, match='but slope k = 1'):
        cfg.with_overrides({'planner.slope': 1.0})
    with pytest.raises(ParameterError, match='has slope 1, but slope k = 0'):
        cfg.with_overrides({'planner.end_z': -4.74})
    new = cfg.with_overrides({'planner.slope': 1.0, 'planner.end_z': -4.74})
    assert new.planner.slope == 1.0 and new.planner.end_z == -4.74


# -- ROS YAML ---------------------------------------------------------------------------------
NON_DEFAULT = {
    'machine.m_boom': 1700.5, 'machine.alpha4': -0.123456789012345, 'soil.form': 'jacobian',
    'soil.coeffs_kn': [1.0, 2.0, 3.5, -1e-5, 0.0, 7.25], 'loop.period': 0.002,
    'loop.mode': 'realtime',
    'planner.profile': 'quintic', 'planner.fit_samples': 1001, 'planner.theta_dg': 0.6,
    'controller.law': 'asmc', 'controller.kp': [1.5, 2.5, 3.5],
    'controller.ks_max': [math.inf, 5000.0, 1e300], 'controller.leakage': 0.25,
    'plant.substeps': 3, 'plant.initial_position': [0.2, -0.7, -1.1], 'plant.max_rate': 12.0,
}


def test_ros_yaml_round_trip() -> None:
    cfg = load_preset('paper_asmc', NON_DEFAULT)
    text = cfg.to_ros_yaml()
    assert text.startswith('# excavator_control run configuration (preset: paper_asmc)')
    doc = yaml.safe_load(text)
    assert set(doc) == {'/**', '/**/planner', '/**/controller', '/**/plant'}
    assert set(doc['/**']['ros__parameters']) == {'machine', 'soil', 'loop'}
    assert doc['/**/controller']['ros__parameters']['kp'] == [1.5, 2.5, 3.5]
    # the task is written under every node that declares it (planner.* in controller, plant)
    for node in ('controller', 'plant'):
        assert doc[f'/**/{node}']['ros__parameters']['planner'] == cfg.planner.to_dict()
    assert doc['/**/planner']['ros__parameters']['theta_dg'] == 0.6
    back = RunConfig(preset=cfg.preset).with_overrides(overrides_from_ros_yaml(doc))
    assert back == cfg
    assert back != load_preset('paper_asmc')          # the overrides really survived


def test_ros_yaml_file_is_a_preset(tmp_path: Path) -> None:
    cfg = load_preset('paper_smc', NON_DEFAULT)
    path = tmp_path / 'my_run.yaml'
    path.write_text(cfg.to_ros_yaml())
    again = load_preset(str(path))
    assert again.preset == 'my_run'
    assert dataclasses.replace(again, preset=cfg.preset) == cfg


def test_overrides_from_ros_yaml_node_sections() -> None:
    doc = {'/**': {'ros__parameters': {'machine': {'a2': 5.0}, 'loop': {'period': 0.01}}},
           'controller': {'ros__parameters': {'kp': [1, 2, 3], 'soil': {'delta': 0.2}}},
           'plant': {'ros__parameters': {'substeps': 2}}}
    assert overrides_from_ros_yaml(doc) == {'machine.a2': 5.0, 'loop.period': 0.01,
                                            'controller.kp': [1, 2, 3], 'soil.delta': 0.2,
                                            'plant.substeps': 2}


def test_overrides_from_ros_yaml_copies_must_agree() -> None:
    """Each node reads its own copy: a file whose copies differ is refused, naming both."""
    doc = yaml.safe_load(RunConfig().with_overrides({'planner.theta_dg': 0.6}).to_ros_yaml())
    assert overrides_from_ros_yaml(doc)['planner.theta_dg'] == 0.6
    doc['/**/plant']['ros__parameters']['planner']['theta_dg'] = 0.5
    with pytest.raises(ParameterError, match=r'^parameter file: planner\.theta_dg is 0\.6 under '
                       r'planner but 0\.5 under plant; every node must read the same value$'):
        overrides_from_ros_yaml(doc)
    doc = {'/**': {'ros__parameters': {'soil': {'delta': 0.1}}},
           'controller': {'ros__parameters': {'soil': {'delta': 0.2}}}}
    with pytest.raises(ParameterError, match=r'soil\.delta is 0\.1 under /\*\* but 0\.2 under '
                       r'controller'):
        overrides_from_ros_yaml(doc)
    same = {'/**': {'ros__parameters': {'soil': {'coeffs_kn': [1, 2.0]}}},
            'plant': {'ros__parameters': {'soil': {'coeffs_kn': [1.0, 2]}}}}
    assert overrides_from_ros_yaml(same) == {'soil.coeffs_kn': [1, 2.0]}


@pytest.mark.parametrize('doc, pattern', [
    ([1, 2], r'expected a mapping of node names'),
    ({'controller': {'kp': 1}}, r"'controller' has no ros__parameters"),
    ({'/**': {'ros__parameters': {'controller': {'kp': [1, 1, 1]}}}},
     r"/\*\* may only hold \['machine', 'soil', 'loop'\], got 'controller\.kp'"),
    ({'driver': {'ros__parameters': {}}}, r"unknown node 'driver'"),
])
def test_overrides_from_ros_yaml_errors(doc: Any, pattern: str) -> None:
    with pytest.raises(ParameterError, match=pattern):
        overrides_from_ros_yaml(doc)


def test_describe_lists_every_field() -> None:
    for cls in SECTIONS.values():
        names = [n for n, _, _ in cls.describe()]
        assert names == [f.name for f in dataclasses.fields(cls)]
        for _, _, meta in cls.describe():
            assert meta['doc']


# -- --set ------------------------------------------------------------------------------------
def test_parse_set_yaml_values() -> None:
    got = parse_set(['controller.kp=[1, 2.5, 3.0e+3]', 'soil.form=jacobian', 'plant.substeps=4',
                     ' loop.period = 0.002', 'controller.ks_max=[.inf, 1, 2]',
                     'planner.profile="quintic"'])
    assert got == {'controller.kp': [1, 2.5, 3000.0], 'soil.form': 'jacobian',
                   'plant.substeps': 4, 'loop.period': 0.002,
                   'controller.ks_max': [math.inf, 1, 2], 'planner.profile': 'quintic'}
    assert isinstance(got['plant.substeps'], int)
    assert parse_set(None) == {} and parse_set([]) == {}
    cfg = RunConfig().with_overrides(got)
    assert cfg.controller.kp == (1.0, 2.5, 3000.0) and cfg.loop.period == 0.002


def test_parse_set_reads_yaml11_exponents_as_numbers() -> None:
    """YAML 1.1 (PyYAML) reads '3e3' and '1e-4' as strings; --set reads them as numbers."""
    got = parse_set(['controller.kp=[1, 2, 3e3]', 'loop.period=1e-4', 'soil.form=jacobian'])
    assert got == {'controller.kp': [1, 2, 3000.0], 'loop.period': 1e-4, 'soil.form': 'jacobian'}
    assert RunConfig().with_overrides(got).loop.period == 1e-4


@pytest.mark.parametrize('item', ['novalue', '=5', ''])
def test_parse_set_rejects(item: str) -> None:
    with pytest.raises(ParameterError, match=re.escape(f'--set {item!r}: expected key=value')):
        parse_set([item])


# -- bounds: every parameter that can hurt the machine ------------------------------------
#: field -> its upper bound (every value reaching the torque or the machine's motion)
BOUNDED = {
    'controller': {'lambda_': 1000.0, 'kp': 1e6, 'ki': 1e6, 'ks': 1e6, 'gamma': 1e9,
                   'estimate_gain': 1000.0, 'ks0': 1e6, 'sigmoid_slope': 1e6, 'leakage': 1000.0,
                   'torque_limit': 1e6, 'stale_periods': 10000, 'hold_kp': 1e8, 'hold_kd': 1e7,
                   'resume_blend': 10.0, 'start_blend': 10.0, 'velocity_max': 10.0,
                   'acceleration_max': 100.0, 'position_min': 2 * math.pi,
                   'position_max': 2 * math.pi, 'nominal_d': 2.0, 'nominal_c': 2.0,
                   'nominal_g': 2.0, 'nominal_b': 2.0, 'nominal_soil': 2.0},
    'plant': {'max_rate': 100.0, 'substeps': 1000, 'noise_q': 0.1, 'noise_qd': 1.0,
              'soil_scale': 10.0, 'mass_scale': 10.0, 'inertia_scale': 10.0},
    'machine': {'a2': 30.0, 'm_boom': 1e5, 'i_boom': 1e7, 'b_boom': 1e7, 'g': 20.0},
    'soil': {'coeffs_kn': 1e4},
}


def _field(section: str, name: str) -> dataclasses.Field:
    return next(f for f in dataclasses.fields(SECTIONS[section]) if f.name == name)


@pytest.mark.parametrize('section, name', [(s, n) for s, d in BOUNDED.items() for n in d])
def test_bound_refuses_above_it_with_its_reason(section: str, name: str) -> None:
    f = _field(section, name)
    hi = BOUNDED[section][name]
    assert f.metadata['hi'] == hi and not f.metadata['allow_inf']
    assert '<=' in f.metadata['doc'] or 'within' in f.metadata['doc'], 'the reason of the bound'
    cls = SECTIONS[section]
    big = hi * 2 if isinstance(hi, float) else hi + 1
    value = [big] * len(f.default) if isinstance(f.default, tuple) else big
    where = f'{section}.{name}' + ('[0]' if isinstance(f.default, tuple) else '')
    with pytest.raises(ParameterError, match=re.escape(f'{where}: must be <= {hi}, got')):
        cls(**{name: value})
    at = [hi] * len(f.default) if isinstance(f.default, tuple) else hi
    if name not in ('position_min', 'position_max', 'torque_limit', 'ks0'):   # cross-checked
        assert getattr(cls(**{name: at}), name) == (tuple(at) if isinstance(at, list) else at)


def test_ks_1e300_is_refused_naming_the_bound() -> None:
    with pytest.raises(ParameterError,
                       match=r'^controller\.ks\[0\]: must be <= 1000000\.0, got 1e\+300$'):
        load_preset('paper_smc', {'controller.ks': [1e300] * 3})


def test_torque_limit_is_finite_and_from_the_machine() -> None:
    with pytest.raises(ParameterError, match=r'^controller\.torque_limit\[2\]: must be finite'):
        ControllerParams(torque_limit=[1e5, 1e5, math.inf])
    doc = _field('controller', 'torque_limit').metadata['doc']
    assert '35 MPa' in doc and 'moment arm' in doc and '500, 250, 150 kN m' in doc
    # .inf stays allowed where the output is bounded by torque_limit anyway
    for name in ('ks_max', 'integral_limit'):
        f = _field('controller', name)
        assert f.metadata['allow_inf'] and 'torque_limit' in f.metadata['doc']


@pytest.mark.parametrize('kw, pattern', [
    (dict(position_min=[1.0, -1.0, -1.0], position_max=[1.0, 1.0, 1.0]),
     r"^controller: position_min must be below position_max for joints \['boom_joint'\]$"),
    (dict(law='asmc', ks0=[10.0, 5.0, 0.0], ks_max=[10.0, 4.0, 1.0]),
     r"^controller: ks0 must not exceed ks_max for joints \['stick_joint'\]$"),
])
def test_controller_cross_field_checks(kw: dict, pattern: str) -> None:
    with pytest.raises(ParameterError, match=pattern):
        ControllerParams(**kw)


def test_new_controller_fields() -> None:
    c = ControllerParams()
    assert c.hold_output == 'pose' and c.hold_kp == (2.0e6, 1.0e6, 2.0e5)
    assert c.hold_kd == (4.0e5, 1.0e5, 2.0e4) and c.start_blend == 0.5
    assert c.velocity_max == (1.0, 1.0, 2.0) and c.acceleration_max == (5.0, 5.0, 10.0)
    for mode in ('pose', 'gravity', 'zero', 'silent'):
        assert ControllerParams(hold_output=mode).hold_output == mode
    with pytest.raises(ParameterError, match=r'^controller\.velocity_max\[1\]: must be > 0\.0'):
        ControllerParams(velocity_max=[1.0, 0.0, 1.0])
    with pytest.raises(ParameterError, match=r'^controller\.hold_kd\[0\]: must be >= 0\.0'):
        ControllerParams(hold_kd=[-1.0, 0.0, 0.0])


def test_paper_plans_are_within_the_trajectory_limits() -> None:
    import numpy as np
    from excavator_control.core.controller import build_plan
    for name in ('paper_smc', 'paper_asmc', 'improved_asmc'):
        cfg = load_preset(name)
        tr = build_plan(cfg).trajectory
        assert np.all(np.abs(tr.velocities).max(axis=0) < cfg.controller.velocity_max), name
        assert np.all(np.abs(tr.accelerations).max(axis=0) < cfg.controller.acceleration_max)
        q = np.asarray(tr.positions)
        assert np.all(q > cfg.controller.position_min) and np.all(q < cfg.controller.position_max)


@pytest.mark.parametrize('name', ['paper_smc', 'paper_asmc', 'improved_asmc',
                                  'improved_asmc_v1'])
def test_torque_limit_leaves_the_presets_results_unchanged(name: str) -> None:
    """The finite default never binds in the presets: the run is bit-identical to one with
    the limit at its bound, and every torque is below half the limit."""
    import numpy as np
    from excavator_control.sim.offline import simulate
    cfg = load_preset(name)
    log, _ = simulate(cfg)
    wide, _ = simulate(cfg.with_overrides({'controller.torque_limit': [1e6] * 3}))
    for col in ('tau', 'q', 'qd', 's', 'ks'):
        assert np.array_equal(getattr(log, col), getattr(wide, col)), col
    peak = np.abs(log.tau).max(axis=0)
    assert np.all(peak < 0.5 * np.array(TORQUE_LIMIT)), peak
    if name == 'paper_smc':
        assert np.round(peak / 1e3, 1).tolist() == [136.9, 38.2, 23.3]


def test_ros_descriptors_carry_the_bounds() -> None:
    """Scalars: the ROS range is the dataclass's [lo, hi]; arrays (no ROS range): the bounds
    in additional_constraints. The dataclass enforces both either way."""
    from rcl_interfaces.msg import ParameterType
    from excavator_control.nodes.ros_params import descriptor
    for section, cls in SECTIONS.items():
        for name, default, meta in cls.describe():
            d = descriptor(name, default, meta)
            lo, hi = meta['lo'], meta['hi']
            if d.type == ParameterType.PARAMETER_DOUBLE and (lo, hi) != (None, None):
                r = d.floating_point_range[0]
                assert (r.from_value, r.to_value) == (-math.inf if lo is None else lo,
                                                      math.inf if hi is None else hi), name
            elif d.type == ParameterType.PARAMETER_INTEGER and (lo, hi) != (None, None):
                r = d.integer_range[0]
                if lo is not None:
                    assert r.from_value == lo, name
                if hi is not None:
                    assert r.to_value == hi, name
            elif hi is not None:
                assert f'<= {hi:g}' in d.additional_constraints, (section, name)
            if hi is not None:
                assert f'{hi:g}' in d.additional_constraints, (section, name)


# -- over a real node's parameter services ------------------------------------------------
#: one changed value per section
ONE_PER_SECTION = {'machine.m_boom': 1700.5, 'soil.delta': 0.2, 'loop.duration': 9.0,
                   'planner.theta_dg': 0.6, 'controller.kp': [50.0, 60.0, 70.0],
                   'plant.substeps': 3}


def _start(processes, name: str, params_file: Path, *args: str):
    from rosfixtures import NODE_MODULES, PYTHON
    return processes.start(name, [PYTHON, '-m', NODE_MODULES[name], '--ros-args',
                                  '--params-file', str(params_file), '-r', f'__node:={name}',
                                  *args])


def _client(col, name: str, proc):
    from rclpy.parameter_client import AsyncParameterClient
    client = AsyncParameterClient(col.node, name)
    t_end = time.monotonic() + 30.0
    while not client.services_are_ready():
        assert proc.returncode is None, f'{name} exited: {proc.text()[-3000:]}'
        assert time.monotonic() < t_end, f'no parameter services of {name}: {proc.text()}'
        time.sleep(0.05)
    return client


def _result(col, fut):
    col.wait_until(fut.done, 10.0, 'the parameter service')
    return fut.result()


def _get(col, client, names: list[str]) -> dict[str, Any]:
    from rclpy.parameter import parameter_value_to_python
    values = _result(col, client.get_parameters(names)).values
    assert len(values) == len(names)
    out = {}
    for n, v in zip(names, values):
        v = parameter_value_to_python(v)
        out[n] = list(v) if not isinstance(v, (str, bytes, int, float, bool)) else v
    return out


def _declared(node: str, cfg: RunConfig) -> dict[str, Any]:
    """Every ROS parameter the node declares from the dataclasses, with its value in cfg."""
    out = {}
    for key in NODE_DECLARES[node]:
        prefix = '' if key == NODE_SECTIONS[node] else f'{key}.'
        out.update({prefix + k: v for k, v in getattr(cfg, key).to_dict().items()})
    return out


@pytest.mark.timeout(120)
@pytest.mark.parametrize('ns', ['', '/excavator1'])
@pytest.mark.parametrize('node', ['planner', 'controller', 'plant'])
def test_one_parameter_file_configures_every_node(procs, collector,  # noqa: F811
                                                  tmp_path: Path, node: str, ns: str) -> None:
    """`excavator params --set ... > f.yaml`; `<node> --ros-args --params-file f.yaml`
    (and ``-r __ns:=/excavator1``): every parameter of every section the node declares reads
    back the file's value."""
    cfg = load_preset('paper_smc', ONE_PER_SECTION)
    path = tmp_path / 'f.yaml'
    path.write_text(cfg.to_ros_yaml())
    proc = _start(procs, node, path, *(['-r', f'__ns:={ns}'] if ns else []))
    collector.start()
    client = _client(collector, f'{ns}/{node}' if ns else node, proc)
    want = _declared(node, cfg)
    got = _get(collector, client, sorted(want))
    assert got == want
    default = _declared(node, RunConfig())
    changed = sorted(k for k in want if want[k] != default[k])
    own = NODE_SECTIONS[node]
    expect = sorted(k if k.partition('.')[0] in NODE_DECLARES[node] and
                    k.partition('.')[0] != own else k.partition('.')[2]
                    for k in ONE_PER_SECTION if k.partition('.')[0] in NODE_DECLARES[node])
    assert changed == expect                  # one value per section the node declares
    assert 'ignoring unknown parameter' not in proc.text()


@pytest.mark.timeout(120)
def test_set_parameters_semantics_over_the_services(procs, collector,  # noqa: F811
                                                    tmp_path: Path) -> None:
    """SetParameters applies each parameter on its own, in order, each validated against the
    values in force; SetParametersAtomically is all or nothing (as README says)."""
    from rclpy.parameter import Parameter
    cfg = load_preset('paper_smc')
    path = tmp_path / 'run.yaml'
    path.write_text(cfg.to_ros_yaml())
    proc = _start(procs, 'controller', path)
    collector.start()
    client = _client(collector, 'controller', proc)

    def get(*names: str) -> list:
        return [_get(collector, client, list(names))[n] for n in names]

    # 1. a value above its bound is refused with a message naming the bound
    r = _result(collector, client.set_parameters([Parameter('ks', value=[1e300] * 3)])).results
    assert not r[0].successful
    assert 'controller.ks[0]: must be <= 1000000.0, got 1e+300' in r[0].reason
    assert get('ks') == [[20000.0, 1500.0, 1200.0]]
    r = _result(collector, client.set_parameters([Parameter('torque_limit',
                                                            value=[1e5, 1e5, math.inf])]))
    assert 'controller.torque_limit[2]: must be finite' in r.results[0].reason
    # a scalar's ROS range refuses it before the dataclass does
    r = _result(collector, client.set_parameters([Parameter('stale_periods', value=20000)]))
    assert not r.results[0].successful and 'out of range' in r.results[0].reason.lower()

    # 2. SetParameters: per parameter, in order, against the values in force
    r = _result(collector, client.set_parameters([
        Parameter('position_min', value=[1.0, 1.0, 1.0]),
        Parameter('position_max', value=[0.5, 0.5, 0.5])])).results
    assert r[0].successful, r[0].reason                    # valid against position_max = 2 pi
    assert not r[1].successful and 'position_min must be below position_max' in r[1].reason
    assert get('position_min', 'position_max') == [[1.0] * 3, [2 * math.pi] * 3]  # in part
    # the same pair in the other order: each is valid against the one before it
    r = _result(collector, client.set_parameters([
        Parameter('position_max', value=[3.0, 3.0, 3.0]),
        Parameter('position_min', value=[-3.0, -3.0, -3.0])])).results
    assert all(x.successful for x in r), r
    assert get('position_min', 'position_max') == [[-3.0] * 3, [3.0] * 3]

    # 3. SetParametersAtomically: validated as a whole, all or nothing
    r = _result(collector, client.set_parameters_atomically([
        Parameter('kp', value=[1.0, 1.0, 1.0]),
        Parameter('position_min', value=[1.0, 1.0, 1.0]),
        Parameter('position_max', value=[0.5, 0.5, 0.5])])).result
    assert not r.successful and 'position_min must be below position_max' in r.reason
    assert get('kp', 'position_min') == [[100.0] * 3, [-3.0] * 3]           # nothing applied
    r = _result(collector, client.set_parameters_atomically([
        Parameter('position_min', value=[1.0, 1.0, 1.0]),
        Parameter('position_max', value=[1.5, 1.5, 1.5])])).result
    assert r.successful, r.reason           # together valid, though position_min alone is not
    assert get('position_min', 'position_max') == [[1.0] * 3, [1.5] * 3]
    assert proc.returncode is None and 'parameter change refused' in proc.text()


# -- overrides of the command line: which ones the node is given, which it does not know --
_FILE = {'/**': {'ros__parameters': {'wild': 1, 'qos_overrides': {'/x': {'depth': 1}}}},
         'controller': {'ros__parameters': {'bare': 1, 'nested': {'x': 1, 'y': {'z': 2}}}},
         '/controller': {'ros__parameters': {'slash': 1}},
         '/*/controller': {'ros__parameters': {'star': 1}},
         '/**/controller': {'ros__parameters': {'dstar': 1}},
         'excavator1': {'controller': {'ros__parameters': {'nsnest': 1}}},
         '/excavator1/controller': {'ros__parameters': {'nsfull': 1}},
         'plant': {'ros__parameters': {'other': 1}}}


def _cli(path: Path, *extra: str) -> list[str]:
    return ['prog', 'positional', '--ros-args', '--params-file', str(path), '-p', 'pp:=1',
            '-p', 'controller:pn:=[1, 2]', '-p', 'plant:po:=1', '--log-level', 'warn',
            '-e', '/enc', *extra, '--', '-p', 'not_ros:=1', '--ros-args', '-p', 'late:=a:=b']


@pytest.mark.parametrize('remap', [[], ['-r', '__ns:=/excavator1'], ['-r', '__node:=plant'],
                                   ['-r', '__ns:=/a/b']])
def test_override_names_are_the_ones_rcl_gives_the_node(tmp_path: Path, remap: list) -> None:
    """The names read from the command line are the overrides rclpy itself gives the node
    (declared from them, ``automatically_declare_parameters_from_overrides``)."""
    import rclpy
    from rclpy.node import Node
    from rclpy.signals import SignalHandlerOptions
    from excavator_control.nodes.ros_params import _SYSTEM_PARAMS, override_names
    path = tmp_path / 'p.yaml'
    path.write_text(yaml.safe_dump(_FILE))
    argv = _cli(path, *remap)
    ctx = rclpy.Context()
    rclpy.init(args=argv, context=ctx, signal_handler_options=SignalHandlerOptions.NO)
    try:
        node = Node('controller', context=ctx, start_parameter_services=False,
                    enable_rosout=False, automatically_declare_parameters_from_overrides=True)
        truth = set(node.list_parameters([], 0).names) - set(_SYSTEM_PARAMS)
        got = override_names(node.get_fully_qualified_name(), argv)
        node.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)
    assert got == truth and 'pp' in got and 'late' in got and 'not_ros' not in got


def test_unknown_overrides_are_named_and_integers_taken_for_doubles(tmp_path: Path) -> None:
    """A misspelt name in the node's section of a file or in a ``-p`` is warned about (not
    the names of other nodes, nor rclpy's own); an integer list for a double array is
    taken as doubles (a read-only one too) and the parameter stays typed double."""
    import rclpy
    from rclpy.parameter import Parameter
    from rclpy.signals import SignalHandlerOptions
    from excavator_control.nodes.controller import ControllerNode
    from excavator_control.nodes.ros_params import warn_unknown_overrides
    path = tmp_path / 'p.yaml'
    path.write_text(yaml.safe_dump({
        'controller': {'ros__parameters': {'kp': [100, 90, 80], 'kpp': [1.0, 1.0, 1.0],
                                           'machine': {'a2': 5.0, 'a22': 1.0},
                                           'loop': {'period': 1}}},
        'plant': {'ros__parameters': {'kpp': 1}}}))
    argv = ['prog', '--ros-args', '--params-file', str(path), '-p', 'use_sim_time:=false',
            '-p', 'controller:lambdaa:=[1.0, 1.0, 1.0]', '-p', 'plant:zz:=1']
    ctx = rclpy.Context()
    rclpy.init(args=argv, context=ctx, signal_handler_options=SignalHandlerOptions.NO)
    try:
        node = ControllerNode('controller', context=ctx)
        try:
            assert warn_unknown_overrides(node, argv) == ['kpp', 'lambdaa', 'machine.a22']
            assert warn_unknown_overrides(node, ['prog', '--ros-args', '-p', 'kp:=1']) == []
            kp = node.get_parameter('kp')
            assert kp.type_ == Parameter.Type.DOUBLE_ARRAY and list(kp.value) == [100, 90, 80]
            assert node.describe_parameter('kp').dynamic_typing is False
            period = node.get_parameter('loop.period')
            assert period.type_ == Parameter.Type.DOUBLE and period.value == 1.0
            assert node.describe_parameter('loop.period').read_only
            assert node.get_parameter('machine.a2').value == 5.0
            res = node.set_parameters([Parameter('kp', value='high')])[0]
            assert not res.successful                       # still typed: a string refused
        finally:
            node.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)


@pytest.mark.parametrize('override, needle', [
    ('kp:=[a, b, c]', 'kp'), ('loop.period:=-1', 'loop.period'), ('loop.period:=0', 'loop'),
])
def test_overrides_of_a_wrong_type_or_range_are_parameter_errors(override: str,
                                                                 needle: str) -> None:
    """A double parameter given a string list, an integer taken as double and range checked
    (``loop.period`` is a double > 0, read-only): ParameterError naming the parameter."""
    import rclpy
    from rclpy.signals import SignalHandlerOptions
    from excavator_control.nodes.controller import ControllerNode
    ctx = rclpy.Context()
    rclpy.init(args=['prog', '--ros-args', '-p', override], context=ctx,
               signal_handler_options=SignalHandlerOptions.NO)
    try:
        with pytest.raises(ParameterError, match=needle):
            ControllerNode('controller', context=ctx).destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)


@pytest.mark.timeout(120)
def test_a_node_process_warns_of_a_misspelt_override(procs, tmp_path: Path) -> None:  # noqa: F811
    """``planner --ros-args --params-file f.yaml -p planner:start_xx:=1.0``: the planner
    names the parameter it does not know and runs on."""
    path = tmp_path / 'f.yaml'
    path.write_text(RunConfig().to_ros_yaml())
    proc = _start(procs, 'planner', path, '-p', 'planner:start_xx:=1.0', '-p', 'kpp:=1')
    t_end = time.monotonic() + 60.0
    while "ignoring unknown parameter(s) ['kpp', 'start_xx']" not in proc.text():
        assert proc.returncode is None, proc.text()
        assert time.monotonic() < t_end, proc.text()
        time.sleep(0.05)
