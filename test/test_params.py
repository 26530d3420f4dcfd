"""Parameters: the paper presets (Section 5), validation messages, YAML round trips."""
from __future__ import annotations

import dataclasses
import math
import re
from pathlib import Path
from typing import Any, Callable

import pytest
import yaml

from excavator_control.params import (JOINTS, SECTIONS, ControllerParams, LoopParams,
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
    assert c.torque_limit == (math.inf,) * 3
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
    assert set(doc) == {'/**', 'planner', 'controller', 'plant'}
    assert set(doc['/**']['ros__parameters']) == {'machine', 'soil', 'loop'}
    assert doc['controller']['ros__parameters']['kp'] == [1.5, 2.5, 3.5]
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
