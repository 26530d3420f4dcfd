"""urdf/excavator_arm.urdf against the model: names, limits, masses, inertias, centres of
gravity, the forward kinematics of every joint and of the tip, and D(q), G(q) built from the
URDF's inertials alone; it loads in urdf_parser_py (the ROS URDF parser) and is installed."""
from __future__ import annotations

import math
import runpy
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
import setuptools

from excavator_control.core.kinematics import joint_positions, tip
from excavator_control.core.model import ExcavatorModel
from excavator_control.core.params import (JOINTS, CONFIG_DIR, ControllerParams, MachineParams,
                                           load_preset)

ROOT = Path(__file__).resolve().parent.parent
URDF = ROOT / 'urdf' / 'excavator_arm.urdf'
LINKS = ('boom', 'stick', 'bucket')


def _vec(text: str | None) -> np.ndarray:
    return np.array([float(x) for x in (text or '0 0 0').split()])


def _rpy(r: float, p: float, y: float) -> np.ndarray:
    """URDF fixed-axis roll, pitch, yaw: R = Rz(y) Ry(p) Rx(r)."""
    cr, sr, cp, sp, cy, sy = (math.cos(r), math.sin(r), math.cos(p), math.sin(p),
                              math.cos(y), math.sin(y))
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return rz @ ry @ rx


def _axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rotation by ``angle`` about the unit ``axis`` (Rodrigues)."""
    k = axis / np.linalg.norm(axis)
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(angle) * kx + (1 - math.cos(angle)) * kx @ kx


def _origin(el: ET.Element | None) -> np.ndarray:
    t = np.eye(4)
    if el is not None:
        t[:3, :3] = _rpy(*_vec(el.get('rpy')))
        t[:3, 3] = _vec(el.get('xyz'))
    return t


class Urdf:
    """The URDF as a kinematic tree, parsed with xml.etree; FK by the URDF's own rules."""

    def __init__(self, path: Path) -> None:
        self.root = ET.parse(path).getroot()
        self.links = {el.get('name'): el for el in self.root.findall('link')}
        self.joints = {el.get('name'): el for el in self.root.findall('joint')}
        self.parent_joint = {el.find('child').get('link'): el for el in self.joints.values()}

    def chain(self, link: str) -> list[ET.Element]:
        """Joints from the root to ``link``."""
        out = []
        while link in self.parent_joint:
            j = self.parent_joint[link]
            out.append(j)
            link = j.find('parent').get('link')
        return out[::-1]

    def pose(self, link: str, q: dict[str, float]) -> np.ndarray:
        """World transform of ``link``'s frame at joint positions ``q``; also the joints'
        axes in the world (for the Jacobians): ``self.axes[name] = (point, axis)``."""
        t = np.eye(4)
        self.axes: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        for j in self.chain(link):
            t = t @ _origin(j.find('origin'))
            kind = j.get('type')
            if kind in ('revolute', 'continuous'):
                axis = _vec(j.find('axis').get('xyz'))
                self.axes[j.get('name')] = (t[:3, 3].copy(), t[:3, :3] @ axis / np.linalg.norm(
                    axis))
                m = np.eye(4)
                m[:3, :3] = _axis_angle(axis, q[j.get('name')])
                t = t @ m
            else:
                assert kind == 'fixed', kind
        return t

    def inertial(self, link: str) -> tuple[float, np.ndarray, np.ndarray]:
        """(mass, CoG in the link frame, inertia tensor about the CoG in the link frame)."""
        el = self.links[link].find('inertial')
        o = _origin(el.find('origin'))
        i = el.find('inertia').attrib
        tensor = np.array([[i['ixx'], i['ixy'], i['ixz']], [i['ixy'], i['iyy'], i['iyz']],
                           [i['ixz'], i['iyz'], i['izz']]], dtype=float)
        r = o[:3, :3]
        return float(el.find('mass').get('value')), o[:3, 3], r @ tensor @ r.T


@pytest.fixture(scope='module')
def urdf() -> Urdf:
    return Urdf(URDF)


def _q(values) -> dict[str, float]:
    return dict(zip(JOINTS, values))


def _random_angles(n: int = 8) -> np.ndarray:
    rng = np.random.default_rng(14)
    return np.vstack([[0.1, -0.6, -1.2], [0.0, 0.0, 0.0],
                      rng.uniform(-math.pi, math.pi, (n, 3))])


def test_names_and_tree(urdf: Urdf) -> None:
    assert urdf.root.get('name') == 'excavator_arm'
    movable = [n for n, j in urdf.joints.items() if j.get('type') != 'fixed']
    assert movable == list(JOINTS)                      # the names of /joint_states
    assert [j.get('name') for j in urdf.chain('bucket_tip')] == [*JOINTS, 'bucket_tip_joint']
    assert [urdf.parent_joint[link].get('name') for link in LINKS] == list(JOINTS)
    roots = set(urdf.links) - set(urdf.parent_joint)
    assert roots == {'base_link'}


def test_joint_origins_are_the_link_lengths(urdf: Urdf) -> None:
    p = MachineParams()
    expect = {'boom_joint': p.a1, 'stick_joint': p.a2, 'bucket_joint': p.a3,
              'bucket_tip_joint': p.a4}
    for name, length in expect.items():
        o = urdf.joints[name].find('origin')
        assert np.array_equal(_vec(o.get('xyz')), [length, 0.0, 0.0]), name
        assert np.array_equal(_vec(o.get('rpy')), [0.0, 0.0, 0.0]), name


def test_limits_are_the_controllers(urdf: Urdf) -> None:
    c = ControllerParams()
    for k, name in enumerate(JOINTS):
        lim = urdf.joints[name].find('limit').attrib
        assert urdf.joints[name].get('type') == 'revolute'
        assert float(lim['lower']) == c.position_min[k]
        assert float(lim['upper']) == c.position_max[k]
        assert float(lim['velocity']) == c.velocity_max[k]
        assert float(lim['effort']) == c.torque_limit[k]


def test_every_preset_has_the_urdfs_machine_and_limits() -> None:
    """The URDF describes one machine: every shipped preset must run that machine."""
    presets = sorted(p.stem for p in CONFIG_DIR.glob('*.yaml'))
    assert {'paper_smc', 'paper_asmc', 'improved_asmc'} <= set(presets)
    for name in presets:
        cfg = load_preset(name)
        assert cfg.machine == MachineParams(), name
        for f in ('position_min', 'position_max', 'velocity_max', 'torque_limit'):
            assert getattr(cfg.controller, f) == getattr(ControllerParams(), f), (name, f)


def test_masses_cogs_and_inertias(urdf: Urdf) -> None:
    p = MachineParams()
    expect = {'boom': (p.m_boom, p.r2, p.alpha2, p.i_boom),
              'stick': (p.m_stick, p.r3, p.alpha3, p.i_stick),
              'bucket': (p.m_bucket, p.r4, p.alpha4, p.i_bucket)}
    for link, (m, r, alpha, i) in expect.items():
        mass, cog, tensor = urdf.inertial(link)
        assert mass == m, link
        np.testing.assert_allclose(cog, [r * math.cos(alpha), 0.0, r * math.sin(alpha)],
                                   rtol=0, atol=1e-12, err_msg=link)
        assert tensor[1, 1] == pytest.approx(i, rel=1e-12), link
        # y (the joint axis) is a principal axis: the planar model's single moment
        assert tensor[0, 1] == tensor[1, 2] == 0.0, link
        ev = np.linalg.eigvalsh(tensor)                 # a physical tensor for 3-D tools
        assert ev.min() > 0 and ev[2] <= ev[0] + ev[1] + 1e-9, link
    assert urdf.links['base_link'].find('inertial') is None
    assert urdf.links['bucket_tip'].find('inertial') is None


def test_forward_kinematics_equals_the_models(urdf: Urdf) -> None:
    p = MachineParams()
    frames = ('boom', 'stick', 'bucket', 'bucket_tip')   # at O2, O3, O4, K
    for q in _random_angles():
        expect = joint_positions(p, q)
        assert expect[3] == tip(p, q)
        for link, (x, z) in zip(frames, expect):
            t = urdf.pose(link, _q(q))
            np.testing.assert_allclose(t[:3, 3], [x, 0.0, z], rtol=0, atol=1e-12,
                                       err_msg=f'{link} at {q}')
            # the link's x axis lies along the model's angle of that link in the x-z plane
            assert t[1, 3] == 0.0 and abs(t[1, 0]) < 1e-15
        phi = float(np.sum(q))
        t = urdf.pose('bucket_tip', _q(q))
        np.testing.assert_allclose(t[:3, 0], [math.cos(phi), 0.0, math.sin(phi)], atol=1e-12)


def test_a_positive_angle_lifts_the_link(urdf: Urdf) -> None:
    """The sign of the axis: +0.1 rad on the boom moves O3 up (z), as kinematics does."""
    z0 = urdf.pose('stick', _q((0.0, 0.0, 0.0)))[2, 3]
    z1 = urdf.pose('stick', _q((0.1, 0.0, 0.0)))[2, 3]
    assert z0 == pytest.approx(0.0, abs=1e-12) and z1 > 0.5
    assert z1 == pytest.approx(joint_positions(MachineParams(), (0.1, 0.0, 0.0))[1][1])


def _dynamics(urdf: Urdf, q: np.ndarray, g: float) -> tuple[np.ndarray, np.ndarray]:
    """D(q) and G(q) from the URDF's inertials: sum over the links of m Jv^T Jv +
    Jw^T I_world Jw and g sum m dz_cog/dq (Jacobians from the joints' world axes)."""
    d = np.zeros((3, 3))
    grav = np.zeros(3)
    for link in LINKS:
        t = urdf.pose(link, _q(q))
        m, cog, tensor = urdf.inertial(link)
        c = t[:3, :3] @ cog + t[:3, 3]
        iw = t[:3, :3] @ tensor @ t[:3, :3].T
        jv = np.zeros((3, 3))
        jw = np.zeros((3, 3))
        for k, name in enumerate(JOINTS):
            if name in urdf.axes:
                point, axis = urdf.axes[name]
                jv[:, k] = np.cross(axis, c - point)
                jw[:, k] = axis
        d += m * jv.T @ jv + jw.T @ iw @ jw
        grav += g * m * jv[2]
    return d, grav


def test_inertia_matrix_and_gravity_from_the_urdf_equal_the_models(urdf: Urdf) -> None:
    """D(q) and G(q) of Eq. (1), built from the URDF alone: masses, CoG offsets (with the
    sign of alpha), inertias about the CoG and the chain all enter."""
    p = MachineParams()
    model = ExcavatorModel(p)
    for q in _random_angles():
        d, grav = _dynamics(urdf, q, p.g)
        np.testing.assert_allclose(d, np.array(model.inertia(q)), rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(grav, model.gravity(q), rtol=1e-12, atol=1e-8)


def test_a_drifted_value_is_caught(tmp_path: Path) -> None:
    """The checks can fail: a stick CoG at -alpha3 changes D and G."""
    text = URDF.read_text()
    p = MachineParams()
    old = f'{p.r3 * math.sin(p.alpha3)!r}'
    assert text.count(old) == 1
    bad = tmp_path / 'bad.urdf'
    bad.write_text(text.replace(old, repr(-p.r3 * math.sin(p.alpha3))))
    q = _random_angles()[2]
    _, grav = _dynamics(Urdf(bad), q, p.g)
    assert not np.allclose(grav, ExcavatorModel(p).gravity(q), rtol=1e-6)


def test_loads_in_the_ros_urdf_parser() -> None:
    from urdf_parser_py.urdf import URDF as Parser
    robot = Parser.from_xml_string(URDF.read_bytes())
    assert robot.get_root() == 'base_link'
    assert robot.get_chain('base_link', 'bucket_tip', links=False) == [
        *JOINTS, 'bucket_tip_joint']
    by_name = {j.name: j for j in robot.joints}
    c = ControllerParams()
    for k, name in enumerate(JOINTS):
        assert by_name[name].limit.effort == c.torque_limit[k]
        assert list(by_name[name].axis) == [0.0, -1.0, 0.0]
    masses = {link.name: link.inertial.mass for link in robot.links if link.inertial}
    p = MachineParams()
    assert masses == {'boom': p.m_boom, 'stick': p.m_stick, 'bucket': p.m_bucket}


def test_setup_installs_the_urdf(monkeypatch: pytest.MonkeyPatch) -> None:
    captured: dict = {}
    monkeypatch.setattr(setuptools, 'setup', lambda **kw: captured.update(kw))
    monkeypatch.chdir(ROOT)
    runpy.run_path(str(ROOT / 'setup.py'))
    files = dict(captured['data_files'])
    assert files['share/excavator_control/urdf'] == ['urdf/excavator_arm.urdf']
