"""The live view's pieces without DDS: the URDF transforms and the side view from the joint
angles, decimation and the tip's trace, the page server's bounded queues, the Foxglove
layout's topics and the page's self-containment.
"""
from __future__ import annotations

import json
import math
import socket
import subprocess
import sys
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from excavator_control.core import kinematics, liveview
from excavator_control.core.params import MachineParams
from excavator_control.nodes import live_out
from excavator_control.nodes.live_page import PAGE, PageOut

ROOT = Path(__file__).resolve().parent.parent


def _rotate(qt, v):
    """Quaternion (x, y, z, w) applied to vector v."""
    x, y, z, w = qt
    u = np.array([x, y, z])
    v = np.asarray(v, dtype=float)
    return v + 2.0 * np.cross(u, np.cross(u, v) + w * v)


def test_urdf_transforms_chain_to_the_models_joint_positions_and_tip():
    p = MachineParams()
    q = (0.4, -1.1, -0.7)
    pos, rot = np.zeros(3), (0.0, 0.0, 0.0, 1.0)
    got = []
    for parent, child, tr, qt in liveview.frame_transforms(p, q):
        pos = pos + _rotate(rot, tr)
        # compose rotations: rot * qt
        x1, y1, z1, w1 = rot
        x2, y2, z2, w2 = qt
        rot = (w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2, w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
               w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2, w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2)
        got.append((pos[0], pos[2]))
        assert pos[1] == pytest.approx(0.0, abs=1e-12)
    want = kinematics.joint_positions(p, q)
    assert np.allclose(got, want, atol=1e-12)          # O2, O3, O4, K
    assert liveview.arm_points(p, q) == [(0.0, 0.0)] + [tuple(map(float, w)) for w in want]


def test_plan_line_is_the_tip_of_the_planned_positions_thinned_keeping_the_last():
    p = MachineParams()
    pos = np.column_stack([np.linspace(0.2, 0.5, 1001), np.full(1001, -1.0),
                           np.linspace(-0.9, -0.6, 1001)])
    line = liveview.plan_line(p, pos, max_points=100)
    assert 50 <= len(line) <= 101
    assert line[0] == pytest.approx(kinematics.tip(p, pos[0]), abs=1e-12)
    assert line[-1] == pytest.approx(kinematics.tip(p, pos[-1]), abs=1e-12)
    assert liveview.plan_line(p, np.zeros((0, 3))) == []


def test_decimator_passes_one_sample_per_period_and_restarts_when_time_goes_back():
    d = liveview.Decimator(20)              # ms
    assert [t for t in range(100) if d.due(t)] == [0, 20, 40, 60, 80]
    assert d.due(50)                        # backwards: afresh
    assert not d.due(60)
    with pytest.raises(ValueError, match='must be > 0'):
        liveview.Decimator(0.0)


def test_trace_keeps_points_apart_bounded_and_clears_on_an_earlier_stamp():
    tr = liveview.Trace(maxlen=3, min_step=0.01)
    assert not tr.add(0, (0.0, 0.0))
    tr.add(1, (0.001, 0.0))                 # too close: not kept
    assert list(tr.points) == [(0.0, 0.0)]
    for k in range(2, 6):
        tr.add(k, (0.1 * k, 0.0))
    assert len(tr.points) == 3 and tr.points[-1] == (0.5, 0.0)
    assert tr.add(2, (1.0, 1.0))            # a new run
    assert list(tr.points) == [(1.0, 1.0)]
    assert (tr.added, tr.clears) == (6, 1)


def test_the_traces_text_is_the_json_of_its_points_ending_at_the_tip():
    """live_out.TraceText against json.dumps of the whole trace, through clears, points
    too close to keep, and more new points between two texts than the trace keeps."""
    rng = np.random.default_rng(3)
    tr = liveview.Trace(maxlen=5, min_step=0.01)
    text = live_out.TraceText(tr)
    t = 0
    for _ in range(300):
        for _ in range(int(rng.integers(0, 8))):
            t = t - 50 if rng.random() < 0.05 else t + 1
            tr.add(t, (float(rng.choice([0.0, rng.normal()])), float(rng.normal())))
        tip = (float(rng.normal()), 0.5) if rng.random() < 0.5 else (
            tr.points[-1] if tr.points else (0.0, 0.0))
        pts = list(tr.points) + ([] if tr.points and tr.points[-1] == tip else [tip])
        assert json.loads(text.text(tip)) == [{'x': x, 'y': 0.0, 'z': z} for x, z in pts]
    assert tr.clears > 3


def test_every_channel_has_a_schema_and_the_layout_reads_only_served_topics():
    assert set(live_out.CHANNELS.values()) <= set(live_out.SCHEMAS)
    layout = json.loads((ROOT / 'foxglove' / 'excavator.json').read_text())
    topics = set()
    for cfg in layout['configById'].values():
        for path in cfg.get('paths', []):
            topics.add(path['value'].split('.')[0])
        topics.update(cfg.get('topics', {}))
        topics.update(layer['topic'] for layer in cfg.get('layers', {}).values()
                      if 'topic' in layer)
        if 'topicToRender' in cfg:
            topics.add(cfg['topicToRender'])
    assert topics and topics <= set(live_out.CHANNELS), topics - set(live_out.CHANNELS)
    assert {'/arm', '/tracking_error', '/torque', '/diagnostics'} <= topics
    setup = (ROOT / 'setup.py').read_text()
    assert "'/foxglove', glob('foxglove/*.json')" in setup and 'live_page/*.html' in setup


def test_page_needs_no_network_and_has_what_the_chromium_test_reads():
    html = PAGE.read_text()
    assert 'http://' not in html and 'https://' not in html and '<link' not in html
    assert 'src=' not in html
    for ident in ('id="mode"', 'id="t"', 'id="reason"', 'id="lifecycle"', "'q-' + i"):
        assert ident in html
    assert live_out.urdf_text().startswith('<?xml')


def test_scene_update_has_the_links_trace_and_a_soil_arrow_at_the_tip_and_the_plan_its_own():
    arm = [(0.0, 0.0), (0.05, 0.0), (4.0, 3.0), (6.0, 1.0), (6.5, -0.5)]
    trace = [{'x': 6.0, 'y': 0.0, 'z': -0.4}, {'x': 6.5, 'y': 0.0, 'z': -0.5}]
    m = json.loads(live_out.scene_update(1_500_000_000, arm, json.dumps(trace),
                                         (2e4, 1e4, 5e3)))
    ents = {e['id']: e for e in m['entities']}
    assert set(ents) == {'links', 'tip_trace', 'soil_force'}
    assert ents['links']['timestamp'] == {'sec': 1, 'nsec': 500_000_000}
    assert [(pt['x'], pt['z']) for pt in ents['links']['lines'][0]['points']] == arm
    assert ents['tip_trace']['lines'][0]['points'] == trace
    plan = live_out.plan_scene(0, [(5.0, -0.5), (7.0, -0.5)])['entities']
    assert [e['id'] for e in plan] == ['planned_line']
    points = plan[0]['lines'][0]['points']
    assert [(pt['x'], pt['z']) for pt in points] == [(5.0, -0.5), (7.0, -0.5)]
    arrow = ents['soil_force']['arrows'][0]
    assert arrow['pose']['position'] == {'x': 6.5, 'y': 0.0, 'z': -0.5}
    o = arrow['pose']['orientation']
    assert -2 * math.atan2(o['y'], o['w']) == pytest.approx(math.atan2(5e3, 2e4))
    nan = json.loads(live_out.scene_update(0, arm, '[]', (math.nan, 0.0, 0.0)))
    assert {e['id']: e for e in nan['entities']}['soil_force']['arrows'] == []
    assert live_out.joint_state(0, ['a'], [math.nan])['position'] == [None]


def test_a_page_that_never_reads_loses_its_oldest_frames_and_holds_up_nothing():
    page = PageOut('127.0.0.1', 0)
    try:
        html = urllib.request.urlopen(f'http://127.0.0.1:{page.port}/', timeout=10).read()
        assert html == PAGE.read_bytes()
        page.publish('status', {'mode': 'RUN'}, latch=True)
        with socket.create_connection(('127.0.0.1', page.port), timeout=10) as s:
            s.sendall(b'GET /events HTTP/1.1\r\nHost: x\r\n\r\n')
            first = b''
            while b'event: status' not in first:
                first += s.recv(4096)       # the latched status comes first
            assert len(page.clients) == 1
            big = {'x': 'y' * 10_000}
            for _ in range(2000):            # ~20 MB to a page that reads nothing more
                page.publish('frame', big)
            assert page.dropped > 0
            assert all(q.qsize() <= q.maxsize for q in page.clients)
    finally:
        page.close()


def test_live_refuses_bad_options_before_serving():
    for args, what in ((['--port', '70000'], '--port 70000'), (['--rate', '0'], '--rate 0'),
                       (['--namespace', '9x'], "namespace '9x'")):
        r = subprocess.run([sys.executable, '-m', 'excavator_control.tools.cli', 'live', *args],
                           capture_output=True, text=True, timeout=60)
        assert r.returncode == 2 and what in r.stderr, r.stderr
