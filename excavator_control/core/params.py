"""Parameters: one frozen dataclass per role, validated in one place.

The dataclass field defaults are the *only* place where default values live.
They are the values of the paper's Section 5 (Xu, Lv, Lu 2020) wherever the
paper gives one; where the paper is silent the choice is documented in the
field's ``doc`` metadata and in the README.

Roles and the ROS node that owns them (YAML ``<node>: ros__parameters:``):

=============  ===========  ===========================================
section        node         dataclass
=============  ===========  ===========================================
``machine``    ``/**``      :class:`MachineParams` (shared)
``soil``       ``/**``      :class:`SoilParams` (shared)
``loop``       ``/**``      :class:`LoopParams` (shared)
``planner``    planner      :class:`TaskParams`
``controller`` controller   :class:`ControllerParams`
``plant``      plant        :class:`PlantParams`
=============  ===========  ===========================================

Shared sections are written under ``/**`` in the YAML files, so every node
reads the same values; inside a node they are declared as ``machine.a2`` etc.
A node also declares the sections of :data:`NODE_DECLARES` that are neither shared
nor its own (the controller and the plant need the digging task: ``planner.start_x``
...); :meth:`RunConfig.to_ros_yaml` writes them under that node too, so one file
configures every node, and :func:`overrides_from_ros_yaml` refuses a file in which
two copies of a value differ.

Bounds: every parameter that reaches the machine's torque has an upper bound with
its reason in its ``doc`` (see :data:`TAU_HI`, :data:`RATE_HI`, :data:`TORQUE_LIMIT`).

This module imports no rclpy: the nodes and the offline tools use it alike.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import yaml

from .controller_params import ControllerParams  # noqa: F401 - re-exported
from .params_base import (  # noqa: F401 - re-exported
    JOINTS, RATE_HI, TAU_HI, TORQUE_LIMIT, ParameterError, _check_number, _coerce, _f, _Params)


#: libyaml's loader when PyYAML has it (the same documents, ~10x faster than the pure-Python
#: one: parsing a recorded run's configuration took 55 ms of ``excavator analyze``)
_YAML_LOADER = getattr(yaml, 'CSafeLoader', yaml.SafeLoader)


def yaml_load(text: str) -> Any:
    """``yaml.safe_load`` with libyaml's parser when available."""
    return yaml.load(text, Loader=_YAML_LOADER)


def _config_dir() -> Path:
    """config/ of the source tree, or share/excavator_control/config of an install."""
    import os
    import sys
    env = os.environ.get('EXCAVATOR_CONFIG_DIR')
    if env:
        return Path(env)
    src = Path(__file__).resolve().parents[2] / 'config'
    if src.is_dir():
        return src
    for base in (Path(__file__).resolve().parents[5], Path(sys.prefix)):
        cand = base / 'share' / 'excavator_control' / 'config'
        if cand.is_dir():
            return cand
    return src


CONFIG_DIR = _config_dir()


@dataclass(frozen=True)
class MachineParams(_Params):
    """Geometry and inertia of boom, stick and bucket (paper Section 5, from its Refs. 26-27)."""

    SECTION = 'machine'
    a1: float = _f(0.05, 'offset O1->O2 (boom pivot) along x1 (<= 30 m: beyond any excavator; '
                   'the nominal model of the controller is built from these values too)',
                   lo=0.0, hi=30.0, unit='m')
    a2: float = _f(5.16, 'boom length O2O3 (<= 30 m: beyond any excavator)', lo=0.0,
                   lo_open=True, hi=30.0, unit='m')
    a3: float = _f(2.59, 'stick length O3O4 (<= 30 m: beyond any excavator)', lo=0.0,
                   lo_open=True, hi=30.0, unit='m')
    a4: float = _f(1.33, 'bucket length O4K (tip K) (<= 30 m: beyond any excavator)', lo=0.0,
                   lo_open=True, hi=30.0, unit='m')
    r2: float = _f(2.71, 'O2G2, boom centre of gravity distance (<= 30 m: beyond any boom)',
                   lo=0.0, hi=30.0, unit='m')
    r3: float = _f(0.64, 'O3G3, stick centre of gravity distance (<= 30 m: beyond any stick)',
                   lo=0.0, hi=30.0, unit='m')
    r4: float = _f(0.65, 'O4G4, bucket centre of gravity distance (<= 30 m: beyond any '
                   'bucket)', lo=0.0, hi=30.0, unit='m')
    alpha2: float = _f(0.2566, 'angle G2 O2 O3', lo=-math.pi, hi=math.pi, unit='rad')
    alpha3: float = _f(0.3316, 'angle G3 O3 O4', lo=-math.pi, hi=math.pi, unit='rad')
    alpha4: float = _f(0.3944, 'angle G4 O4 K', lo=-math.pi, hi=math.pi, unit='rad')
    m_boom: float = _f(1566.0, 'boom mass (<= 1e5 kg: beyond the attachment of the largest '
                       'mining shovels)', lo=0.0, lo_open=True, hi=1e5, unit='kg')
    m_stick: float = _f(735.0, 'stick mass (<= 1e5 kg: beyond any excavator)', lo=0.0,
                        lo_open=True, hi=1e5, unit='kg')
    m_bucket: float = _f(432.0, 'bucket mass (<= 1e5 kg: beyond any excavator)', lo=0.0,
                         lo_open=True, hi=1e5, unit='kg')
    i_boom: float = _f(14250.6, 'boom moment of inertia about G2 (<= 1e7 kg m^2: 1e5 kg at '
                       '10 m)', lo=0.0, lo_open=True, hi=1e7, unit='kg m^2')
    i_stick: float = _f(727.7, 'stick moment of inertia about G3 (<= 1e7 kg m^2: 1e5 kg at '
                        '10 m)', lo=0.0, lo_open=True, hi=1e7, unit='kg m^2')
    i_bucket: float = _f(224.6, 'bucket moment of inertia about G4 (<= 1e7 kg m^2: 1e5 kg at '
                         '10 m)', lo=0.0, lo_open=True, hi=1e7, unit='kg m^2')
    b_boom: float = _f(0.0, 'viscous friction of the boom joint (paper gives no value: 0; '
                       '<= 1e7: 1e6 N m, the bound of any joint, at 0.1 rad/s)', lo=0.0,
                       hi=1e7, unit='N m s/rad')
    b_stick: float = _f(0.0, 'viscous friction of the stick joint (paper gives no value: 0; '
                        '<= 1e7: 1e6 N m at 0.1 rad/s)', lo=0.0, hi=1e7, unit='N m s/rad')
    b_bucket: float = _f(0.0, 'viscous friction of the bucket joint (paper gives no value: 0; '
                         '<= 1e7: 1e6 N m at 0.1 rad/s)', lo=0.0, hi=1e7, unit='N m s/rad')
    g: float = _f(9.8, 'gravity; z axis points up (<= 20: no site has twice Earth\'s)', lo=0.0,
                  hi=20.0, unit='m/s^2')


@dataclass(frozen=True)
class SoilParams(_Params):
    """Soil force of Section 5: F(t) polynomial in kN over the dig, split by delta."""

    SECTION = 'soil'
    form: str = _f('paper', "soil torque: 'paper' (Eq. 1 as printed) or 'jacobian' (-J^T F)",
                   choices=('paper', 'jacobian', 'none'))
    coeffs_kn: tuple[float, ...] = _f(
        (1.2752e-2, -6.2159e-1, 7.0881, -30.5077, 46.3161, -1.8052),
        'F(t) polynomial coefficients in kN, highest power first (paper Section 5; each '
        '|c| <= 1e4: the controller compensates 0.95 F, and the paper\'s largest is 46)',
        lo=-1e4, hi=1e4)
    delta: float = _f(0.1, 'angle of F to the task surface: Ft = F cos(delta), Fn = F sin(delta)',
                      lo=-math.pi, hi=math.pi, unit='rad')
    duration: float = _f(6.0, 'F(t) acts for 0 <= t - start_time <= duration, zero outside',
                         lo=0.0, unit='s')
    start_time: float = _f(0.0, 'time at which the dig (and F) starts', unit='s')


@dataclass(frozen=True)
class LoopParams(_Params):
    """Timing of the closed loop, shared by every node."""

    SECTION = 'loop'
    period: float = _f(0.001, 'control period (ZOH torque over each period)', lo=1e-5,
                       hi=1.0, unit='s', read_only=True)
    duration: float = _f(7.0, 'length of a run: the 6 s dig plus 1 s hold', lo=0.0,
                         lo_open=True, unit='s', read_only=True)
    mode: str = _f('lockstep', "'lockstep': plant steps when the command arrives (sim time); "
                   "'realtime': plant steps on a steady wall-clock timer",
                   choices=('lockstep', 'realtime'), read_only=True)


@dataclass(frozen=True)
class TaskParams(_Params):
    """Straight-line digging task of the bucket tip K (paper Section 3 and 5)."""

    SECTION = 'planner'
    start_x: float = _f(7.3, 'tip start x1 (within +-50 m: beyond any reach)', lo=-50.0,
                        hi=50.0, unit='m')
    start_z: float = _f(-1.74, 'tip start z1 (z up; within +-50 m)', lo=-50.0, hi=50.0, unit='m')
    end_x: float = _f(4.3, 'tip end x1 (within +-50 m)', lo=-50.0, hi=50.0, unit='m')
    end_z: float = _f(-1.74, 'tip end z1 (z up; within +-50 m)', lo=-50.0, hi=50.0, unit='m')
    slope: float = _f(0.0, 'slope k of the task surface; the line must lie on it', lo=-10.0,
                      hi=10.0)
    theta_dg: float = _f(math.pi / 6, 'digging angle (bucket bottom to surface)', unit='rad')
    theta_b: float = _f(0.925, 'angle of bucket bottom to O4x4', unit='rad')
    duration: float = _f(6.0, 'time to cover the line', lo=0.0, lo_open=True, unit='s')
    start_time: float = _f(0.0, 'time the line starts (trajectory header.stamp)', lo=0.0,
                           unit='s')
    profile: str = _f('trapezoid', "tangential speed: 'trapezoid' (our reading of Fig. 4) or "
                      "'quintic' (smooth)", choices=('trapezoid', 'quintic'))
    accel_time: float = _f(1.0, 'trapezoid acceleration time (Fig. 4 not given: assumed)',
                           lo=0.0, unit='s')
    decel_time: float = _f(1.0, 'trapezoid deceleration time (Fig. 4 not given: assumed)',
                           lo=0.0, unit='s')
    reference: str = _f('fit', "what the controller tracks: 'fit' (fifth-order polynomials, "
                        "as the paper) or 'ik' (exact IK path)", choices=('fit', 'ik'))
    fit_order: int = _f(5, 'order of the polynomial fit per joint', lo=1, hi=9)
    fit_samples: int = _f(601, 'IK samples the fit is made from', lo=10, hi=1_000_000)
    end_blend: float = _f(0.0, 'if > 0, bring the reference to rest over this time after the '
                          'line with a quintic from the end state (paper/default: 0, hold the '
                          'final pose at once)', lo=0.0, hi=10.0, unit='s')
    point_period: float = _f(0.01, 'spacing of the JointTrajectory points', lo=1e-4, hi=1.0,
                             unit='s')

    def _check(self) -> None:
        if self.accel_time + self.decel_time > self.duration:
            raise ParameterError(
                f'planner: accel_time + decel_time = {self.accel_time + self.decel_time} s '
                f'exceeds duration {self.duration} s')
        dx, dz = self.end_x - self.start_x, self.end_z - self.start_z
        if math.hypot(dx, dz) == 0.0:
            raise ParameterError('planner: start and end point are the same')
        # the line has to lie on the task surface of slope k (Eq. 2 uses k for the attitude)
        if abs(dz - self.slope * dx) > 1e-6 * max(1.0, math.hypot(dx, dz)):
            raise ParameterError(
                f'planner: the line ({self.start_x}, {self.start_z}) -> ({self.end_x}, '
                f'{self.end_z}) has slope {(dz / dx if dx else math.inf) + 0.0:.6g}, '
                f'but slope k = {self.slope}')


@dataclass(frozen=True)
class PlantParams(_Params):
    """Simulated excavator: true model integrated with RK4 under a ZOH torque."""

    SECTION = 'plant'
    joints: tuple[str, ...] = _f(JOINTS, 'joint names published on /joint_states',
                                 read_only=True)
    initial_position: tuple[float, ...] = _f((0.1, -0.6, -1.2), 'initial joint angles (paper)',
                                             lo=-2 * math.pi, hi=2 * math.pi, unit='rad',
                                             read_only=True)
    initial_velocity: tuple[float, ...] = _f((0.0, 0.0, 0.0), 'initial joint rates (at rest)',
                                             lo=-10.0, hi=10.0, unit='rad/s', read_only=True)
    substeps: int = _f(1, 'RK4 steps per control period (<= 1000: the plant\'s cost per '
                       'period grows with it; 1 us steps at 1 ms)', lo=1, hi=1000)
    soil_scale: float = _f(1.0, 'true soil force = soil_scale * F(t) (<= 10: ten times the '
                           'paper\'s soil force, a robustness study, not a soil)', lo=0.0,
                           hi=10.0)
    mass_scale: tuple[float, ...] = _f((1.0, 1.0, 1.0), 'true masses of boom, stick, bucket = '
                                       'mass_scale * machine masses (robustness studies; <= 10: '
                                       'another machine, not a robustness margin)',
                                       lo=0.0, lo_open=True, hi=10.0)
    inertia_scale: tuple[float, ...] = _f((1.0, 1.0, 1.0), 'true inertias = inertia_scale * '
                                          'machine inertias (robustness studies; <= 10: another '
                                          'machine)', lo=0.0, lo_open=True, hi=10.0)
    noise_q: float = _f(0.0, 'std of Gaussian noise on the measured joint angles (<= 0.1 rad: '
                        'beyond, a broken encoder, not noise)', lo=0.0, hi=0.1, unit='rad')
    noise_qd: float = _f(0.0, 'std of Gaussian noise on the measured joint rates (<= 1 rad/s: '
                         'the arm\'s own rates are below 1 rad/s)', lo=0.0, hi=1.0,
                         unit='rad/s')
    noise_seed: int = _f(0, 'seed of the measurement noise', lo=0)
    max_rate: float = _f(50.0, 'a joint rate above this means divergence: the plant stops '
                         '(<= 100 rad/s: an excavator joint moves below ~1.5 rad/s; at 100 '
                         'rad/s a 1 ms step turns a joint 0.1 rad)', lo=0.0, lo_open=True,
                         hi=100.0, unit='rad/s')
    actuator_delay: float = _f(0.0, 'transport delay of every joint between the command and '
                               'its torque, in the nearest whole number of plant steps (0: '
                               'none; <= 1 s: field papers report up to 0.5 s end to end)',
                               lo=0.0, hi=1.0, unit='s')
    actuator_lag: float = _f(0.0, 'time constant of the first-order lag of every joint\'s '
                             'torque behind its delayed command (0: none; <= 1 s: a valve and '
                             'cylinder slower than that is no torque source). Delay and lag '
                             'both 0: the ideal torque source, without the limits below',
                             lo=0.0, hi=1.0, unit='s')
    actuator_rate_limit: tuple[float, ...] = _f(
        tuple(10.0 * x for x in TORQUE_LIMIT), "largest rate of each joint's torque: a 20 t "
        "machine builds its relief pressure in ~0.1 s (5, 2.5, 1.5 MN m/s; docs/PARAMETERS.md)"
        ' (> 0; .inf: none)', lo=0.0, lo_open=True, allow_inf=True, unit='N m/s')
    actuator_torque_limit: tuple[float, ...] = _f(
        TORQUE_LIMIT, "largest |torque| of each joint: the cylinder force at the 35 MPa relief "
        'pressure times its moment arm (as controller.torque_limit; <= 1e6 N m)', lo=0.0,
        lo_open=True, hi=TAU_HI, unit='N m')
    actuator_dead_band: tuple[float, ...] = _f(
        (0.0, 0.0, 0.0), 'a delayed command |u| <= dead band gives no torque, a larger one '
        'u - dead band * sign(u) (a valve\'s overlap; <= 1e5 N m: two thirds of the bucket\'s '
        'torque limit)', lo=0.0, hi=1e5, unit='N m')


@dataclass(frozen=True)
class GuardParams(_Params):
    """The controller's tracking guard: HOLD when the law loses the arm (a delayed machine, a
    law that diverges), before the arm is lost. Measured on the paper runs (offline, noise
    5e-4 rad / 5e-3 rad/s included): |θ − θd| at most 0.083 rad (paper_asmc, bucket), |θ̇| at
    most 0.57 times velocity_max (improved_asmc, stick); the example bridge stopped for 0.2 s
    (test_bridge) ran a joint at up to 2.6 times velocity_max after it."""

    SECTION = 'guard'
    enabled: bool = _f(True, 'HOLD when a joint breaks error_max or velocity_factor for '
                       '`periods` consecutive periods (false: no tracking guard)')
    error_max: tuple[float, ...] = _f((0.3, 0.3, 0.3), 'a joint\'s tracking error |θ − θd| '
                                      'beyond this is counted (<= 2 rad; the paper runs peak '
                                      'at 0.083 rad)', lo=0.0, lo_open=True, hi=2.0,
                                      unit='rad')
    velocity_factor: float = _f(4.0, 'a joint\'s measured |θ̇| beyond velocity_factor times '
                                'controller.velocity_max is counted (within [1, 10]; the '
                                'paper runs peak at 0.57, an arm that ran blind for 0.2 s '
                                'at 2.6)', lo=1.0, hi=10.0)
    periods: int = _f(10, 'consecutive periods beyond a bound that HOLD (within [1, 1000])',
                      lo=1, hi=1000)
    hold_s: float = _f(0.5, 'the guard\'s HOLD lasts at least this long in the machine\'s '
                       'time (its stamps): the hold output brakes the arm before the law '
                       'resumes (<= 10 s)', lo=0.0, hi=10.0, unit='s')
    max_holds: int = _f(2, 'the guard HOLD that is this many since activation lasts until the '
                        'controller is activated again (the law lost the arm again: it will '
                        'not track this machine; within [1, 100])', lo=1, hi=100)


SECTIONS: dict[str, type[_Params]] = {
    'machine': MachineParams, 'soil': SoilParams, 'loop': LoopParams,
    'planner': TaskParams, 'controller': ControllerParams, 'plant': PlantParams,
    'guard': GuardParams,
}
SHARED = ('machine', 'soil', 'loop')
#: each node's own section (YAML ``<node>: ros__parameters:``, declared without prefix)
NODE_SECTIONS = {'planner': 'planner', 'controller': 'controller', 'plant': 'plant'}
#: every section each node declares: the shared ones, the others' with their section
#: name as prefix (``planner.theta_dg`` in the controller), its own without prefix
NODE_DECLARES: dict[str, tuple[str, ...]] = {
    'planner': (*SHARED, 'planner'),
    # the soil load acts along the task line, at the task's angles
    'controller': (*SHARED, 'planner', 'controller', 'guard'),
    'plant': (*SHARED, 'planner', 'plant'),
}


def node_borrowed(node: str) -> tuple[str, ...]:
    """The sections ``node`` declares that are neither shared nor its own (``planner``)."""
    return tuple(k for k in NODE_DECLARES[node] if k not in SHARED and k != NODE_SECTIONS[node])


@dataclass(frozen=True)
class RunConfig:
    """Every parameter of one closed-loop run."""

    machine: MachineParams = field(default_factory=MachineParams)
    soil: SoilParams = field(default_factory=SoilParams)
    loop: LoopParams = field(default_factory=LoopParams)
    planner: TaskParams = field(default_factory=TaskParams)
    controller: ControllerParams = field(default_factory=ControllerParams)
    plant: PlantParams = field(default_factory=PlantParams)
    guard: GuardParams = field(default_factory=GuardParams)
    preset: str = ''

    def to_dict(self) -> dict[str, dict[str, Any]]:
        return {name: getattr(self, name).to_dict() for name in SECTIONS}

    def to_ros_yaml(self) -> str:
        """The whole configuration as one ROS 2 parameter file for every node.

        Shared sections under ``/**``; each node's own section under ``/**/<node>`` (the node
        of that name in any namespace, so ``-r __ns:=/excavator1`` keeps the file working),
        followed by a copy of every other section it declares (:func:`node_borrowed`: the
        task under ``controller: planner:`` and ``plant: planner:``).
        """
        shared = {name: getattr(self, name).to_dict() for name in SHARED}
        doc: dict[str, Any] = {'/**': {'ros__parameters': shared}}
        for node, section in NODE_SECTIONS.items():
            body = getattr(self, section).to_dict()
            for other in node_borrowed(node):
                body[other] = getattr(self, other).to_dict()
            doc[f'/**/{node}'] = {'ros__parameters': body}
        head = (f'# excavator_control run configuration (preset: {self.preset or "-"}); '
                f'one file for every node (in any namespace: /**/<node>)\n')
        for other in dict.fromkeys(o for n in NODE_SECTIONS for o in node_borrowed(n)
                                   if o in NODE_SECTIONS.values()):    # copies of a node's
            nodes = [n for n in NODE_SECTIONS if other in node_borrowed(n)]
            head += (f'# {other}: also under {" and ".join(nodes)} (declared there as '
                     f'{other}.*): change every copy, or use excavator params --set\n')
        return head + yaml.safe_dump(doc, sort_keys=False, default_flow_style=None)

    def with_overrides(self, overrides: Mapping[str, Any]) -> 'RunConfig':
        """Apply ``{'section.name': value}`` overrides, all or none."""
        per: dict[str, dict[str, Any]] = {}
        for key, value in overrides.items():
            section, _, name = key.partition('.')
            if section not in SECTIONS or not name:
                raise ParameterError(
                    f'{key!r}: expected section.name with section one of {list(SECTIONS)}')
            per.setdefault(section, {})[name] = value
        changes = {s: SECTIONS[s].from_dict(d, base=getattr(self, s)) for s, d in per.items()}
        return dataclasses.replace(self, **changes)


def _flatten(d: Mapping[str, Any], prefix: str = '') -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f'{prefix}{k}'
        if isinstance(v, Mapping):
            out.update(_flatten(v, key + '.'))
        else:
            out[key] = v
    return out


def overrides_from_ros_yaml(doc: Mapping[str, Any]) -> dict[str, Any]:
    """Turn a ROS 2 parameter file into ``{'section.name': value}``.

    A value may appear in several places (``planner: theta_dg`` and the copies under
    ``controller: planner:`` and ``plant: planner:``; a shared one under ``/**`` and a
    node): the copies must agree, since each node reads its own; differing copies are
    refused, naming both places.
    """
    out: dict[str, Any] = {}
    where: dict[str, str] = {}
    if not isinstance(doc, Mapping):
        raise ParameterError('parameter file: expected a mapping of node names')

    def put(key: str, value: Any, place: str) -> None:
        if key in out and not _same(out[key], value):
            raise ParameterError(
                f'parameter file: {key} is {out[key]!r} under {where[key]} but {value!r} '
                f'under {place}; every node must read the same value')
        out.setdefault(key, value)
        where.setdefault(key, place)

    for node, body in doc.items():
        if not isinstance(body, Mapping) or 'ros__parameters' not in body:
            raise ParameterError(f'parameter file: {node!r} has no ros__parameters')
        params = _flatten(body['ros__parameters'] or {})
        node_name = str(node).lstrip('/')
        if node_name != '**' and '/' in node_name:      # /**/controller, /ns/controller
            node_name = node_name.rsplit('/', 1)[1]
        if node_name == '**':
            for k, v in params.items():
                if k.partition('.')[0] not in SHARED:
                    raise ParameterError(
                        f'parameter file: /** may only hold {list(SHARED)}, got {k!r}')
                put(k, v, '/**')
        elif node_name in NODE_SECTIONS:
            prefixed = (*SHARED, *node_borrowed(node_name))
            for k, v in params.items():
                if k.partition('.')[0] in prefixed:
                    put(k, v, node_name)
                else:
                    put(f'{NODE_SECTIONS[node_name]}.{k}', v, node_name)
        else:
            raise ParameterError(
                f'parameter file: unknown node {node!r}; expected /** or {list(NODE_SECTIONS)}')
    return out


def _same(a: Any, b: Any) -> bool:
    """Two YAML values equal as parameters (lists and tuples alike, 1 == 1.0, nan == nan)."""
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return bool(a == b)


def preset_path(name: str) -> Path:
    path = Path(name)
    if path.suffix in ('.yaml', '.yml') and path.exists():
        return path
    path = CONFIG_DIR / f'{name}.yaml'
    if not path.exists():
        known = sorted(p.stem for p in CONFIG_DIR.glob('*.yaml'))
        raise ParameterError(f'unknown preset {name!r}; known presets: {known}')
    return path


def load_preset(name: str, overrides: Mapping[str, Any] | None = None) -> RunConfig:
    """Load ``config/<name>.yaml`` (or a path) on top of the defaults, then ``overrides``."""
    path = preset_path(name)
    doc = yaml_load(path.read_text()) or {}
    values = overrides_from_ros_yaml(doc)
    values.update(overrides or {})
    return RunConfig(preset=path.stem).with_overrides(values)


def parse_set(items: list[str] | None) -> dict[str, Any]:
    """Parse ``--set key=value`` items; values are YAML (numbers, lists, strings)."""
    out: dict[str, Any] = {}
    for item in items or []:
        key, sep, raw = item.partition('=')
        if not sep or not key:
            raise ParameterError(f'--set {item!r}: expected key=value, e.g. controller.kp=[1,2,3]')
        out[key.strip()] = _numbers(yaml_load(raw))
    return out


def _numbers(v: Any) -> Any:
    """YAML 1.1 reads 1e-4 as a string: read such strings as numbers."""
    if isinstance(v, list):
        return [_numbers(x) for x in v]
    if isinstance(v, str):
        try:
            return float(v)
        except ValueError:
            return v
    return v
