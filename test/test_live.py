"""The live view end to end: ``excavator run --live``, ``excavator live`` joined to a
namespaced loop and ``excavator live --bag``, watched by an independent Foxglove client
(test/clients/foxglove_client.py) and by headless Chromium; what they show is compared
with the bag of the same run, and the bag with ``excavator offline`` (bit-identical).
"""
from __future__ import annotations

import base64
import json
import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

import rosfixtures  # noqa: F401  (environment: LOCALHOST, the run's ROS_DOMAIN_ID)
from rosfixtures import ExcavatorCli as Proc

sys.path.insert(0, str(Path(__file__).resolve().parent / 'clients'))
from foxglove_client import SUBPROTOCOLS, FoxgloveClient  # noqa: E402

from excavator_control.core import kinematics  # noqa: E402
from excavator_control.core.params import load_preset  # noqa: E402
from excavator_control.core.trajectory import TrajectorySampler  # noqa: E402

pytestmark = [pytest.mark.dds, pytest.mark.timeout(240)]
CHANNELS = ['/joint_states', '/controller/reference', '/tracking_error', '/torque',
            '/plant/soil_force', '/diagnostics', '/controller/supervisor',
            '/controller/lifecycle_state', '/robot_description', '/tf', '/arm']
WATCH = ['/joint_states', '/arm', '/tracking_error', '/torque', '/tf', '/robot_description',
         '/controller/supervisor', '/plant/soil_force']
DURATION = 1.5


def free_port() -> int:
    """A port the OS says is free on 127.0.0.1 whose next port is free too (the page)."""
    for _ in range(50):
        with socket.socket() as s:
            s.bind(('127.0.0.1', 0))
            port = s.getsockname()[1]
        if port >= 65535:
            continue
        with socket.socket() as s2:
            try:
                s2.bind(('127.0.0.1', port + 1))
            except OSError:
                continue
        return port
    raise RuntimeError('no free pair of ports')


def watch(url: str, procs: list[Proc], topics: list[str] = WATCH) -> FoxgloveClient:
    """Connect, check the advertisements, subscribe to ``topics`` and gather until every
    process in ``procs`` has exited (the first one to end the run)."""
    c = FoxgloveClient(url, timeout=60.0)
    assert c.subprotocol in SUBPROTOCOLS
    c.wait_advertised(CHANNELS)
    c.subscribe(topics)
    t_end = time.monotonic() + 180
    while procs[0].popen.poll() is None and time.monotonic() < t_end:
        c.pump(0.2)
    c.pump(0.5)
    return c


@pytest.fixture(scope='module')
def live_run(tmp_path_factory):
    """``excavator run --live PORT`` (lockstep, recorded) watched from start to end."""
    tmp = tmp_path_factory.mktemp('live_run')
    out, port = tmp / 'run', free_port()
    p = Proc(['run', '--preset', 'paper_smc', '--no-progress', '--out', str(out), '--live',
              str(port), '--set', f'loop.duration={DURATION}'], tmp)
    stalled = None
    try:
        # a viewer that subscribes to everything and then reads nothing (websockets stops
        # reading the socket after max_queue frames) and a page that reads nothing: the loop
        # must not notice them
        stalled = FoxgloveClient(f'ws://127.0.0.1:{port}', timeout=60.0)
        stalled.wait_advertised(CHANNELS)
        stalled.subscribe(CHANNELS)
        page = socket.create_connection(('127.0.0.1', port + 1), timeout=10)
        page.sendall(b'GET /events HTTP/1.1\r\nHost: x\r\n\r\n')
        client = watch(f'ws://127.0.0.1:{port}', [p])
        rc, text = p.wait(60)
        client.close()
        page.close()
    finally:
        p.close()
        if stalled is not None:
            stalled.ws.close_socket()     # no closing handshake: it never read
    assert rc == 0, text
    from excavator_control.analysis import load_run
    return {'out': out, 'text': text, 'client': client, 'run': load_run(out / 'bag'),
            'port': port}


def check_against_bag(client: FoxgloveClient, run, min_states: int = 5) -> None:
    """Every joint state, error, torque and scene update the client got is the bag's."""
    index = {int(t): k for k, t in enumerate(run.t_ns)}
    p = run.cfg.machine
    js = client.messages.get('/joint_states', [])
    assert len(js) >= min_states, {k: len(v) for k, v in client.messages.items()}
    for log_time, m in js:
        t = m['header']['stamp']['sec'] * 1_000_000_000 + m['header']['stamp']['nanosec']
        assert log_time == t
        k = index[t]
        assert m['name'] == list(run.joints)
        assert m['position'] == run.q[k].tolist()           # exactly the bag's values
        assert m['velocity'] == run.qd[k].tolist()
    plan = TrajectorySampler(run.trajectory.plan)

    def at(m):
        t = m['header']['stamp']['sec'] * 1_000_000_000 + m['header']['stamp']['nanosec']
        return t, index[t]
    errors = client.messages.get('/tracking_error', [])
    assert len(errors) >= min_states
    for _, m in errors:            # the error from the plan the controller published
        t, k = at(m)
        assert m['position'] == [a - b for a, b in zip(plan.sample(t)[0], run.q[k].tolist())]
    torques = client.messages.get('/torque', [])
    assert len(torques) >= min_states
    for _, m in torques:           # the torque the state reports
        assert m['effort'] == run.effort[at(m)[1]].tolist()
    soil = client.messages.get('/plant/soil_force', [])
    assert len(soil) >= min_states
    for _, m in soil:              # the simulated plant's model gives the force it applied
        assert [m['vector'][c] for c in 'xyz'] == run.soil[at(m)[1]].tolist()
    scenes = client.messages.get('/arm', [])
    assert scenes, 'no scene update'
    plans = [m for _, m in scenes if [e['id'] for e in m['entities']] == ['planned_line']]
    assert plans and len(plans[-1]['entities'][0]['lines'][0]['points']) >= 2
    for _, m in scenes:
        ents = {e['id']: e for e in m['entities']}
        if m in plans:
            continue
        assert set(ents) == {'links', 'tip_trace', 'soil_force'}
        ts = ents['links']['timestamp']
        k = index[ts['sec'] * 1_000_000_000 + ts['nsec']]
        links = [(pt['x'], pt['z']) for pt in ents['links']['lines'][0]['points']]
        want = [(0.0, 0.0)] + kinematics.joint_positions(p, run.q[k].tolist())
        assert np.allclose(links, want, rtol=0, atol=1e-12)
        trace = ents['tip_trace']['lines'][0]['points']
        assert (trace[-1]['x'], trace[-1]['z']) == pytest.approx(
            kinematics.tip(p, run.q[k].tolist()), abs=1e-12)
    tfs = client.messages.get('/tf', [])
    assert tfs
    _, m = tfs[-1]
    boom = next(tr for tr in m['transforms'] if tr['child_frame_id'] == 'boom')
    k = index[boom['timestamp']['sec'] * 1_000_000_000 + boom['timestamp']['nsec']]
    assert boom['parent_frame_id'] == 'base_link'
    assert -2 * math.atan2(boom['rotation']['y'], boom['rotation']['w']) == \
        pytest.approx(run.q[k][0], abs=1e-12)
    urdf = client.messages['/robot_description'][0][1]['data']
    assert '<robot name="excavator_arm">' in urdf


def test_run_live_advertises_and_streams_the_runs_joint_states_and_scene(live_run):
    c = live_run['client']
    assert set(CHANNELS) <= set(c.topics())
    schemas = {t: ch['schemaName'] for t, ch in c.topics().items()}
    assert schemas['/joint_states'] == 'sensor_msgs/msg/JointState'
    assert schemas['/arm'] == 'foxglove.SceneUpdate'
    assert schemas['/tf'] == 'foxglove.FrameTransforms'
    assert schemas['/diagnostics'] == 'diagnostic_msgs/msg/DiagnosticArray'
    assert all(ch['encoding'] == 'json' and ch['schemaEncoding'] == 'jsonschema'
               for ch in c.topics().values())
    check_against_bag(c, live_run['run'])
    sup = c.messages['/controller/supervisor'][-1][1]
    assert sup['message'] == 'RUN' and {'key': 'lifecycle', 'value': 'active'} in sup['values']
    assert f'ws://127.0.0.1:{live_run["port"]}' in live_run['text']
    assert f'http://127.0.0.1:{live_run["port"] + 1}/' in live_run['text']


def test_lockstep_with_the_view_attached_records_the_offline_run_bit_for_bit(live_run):
    from excavator_control.sim.offline import simulate
    run = live_run['run']
    log, _ = simulate(load_preset('paper_smc', {'loop.duration': DURATION}))
    np.testing.assert_array_equal(run.t_ns, log.t_ns)
    np.testing.assert_array_equal(run.q, log.q)
    np.testing.assert_array_equal(run.tau, log.tau)
    s = json.loads((live_run['out'] / 'summary.json').read_text())
    assert s['recording']['complete'] and s['exit_codes']['live'] == 0, s


@pytest.fixture(scope='module')
def ns_run(tmp_path_factory):
    """``excavator live --namespace digger7`` started first, then a loop there (sqlite3)."""
    tmp = tmp_path_factory.mktemp('ns_run')
    out, port = tmp / 'ns', free_port()
    viewer = Proc(['live', '--namespace', 'digger7', '--port', str(port)], tmp)
    loop = Proc(['run', '--preset', 'paper_smc', '--no-progress', '--out', str(out),
                 '--namespace', 'digger7', '--storage', 'sqlite3',
                 '--set', f'loop.duration={DURATION}'], tmp)
    try:
        client = watch(f'ws://127.0.0.1:{port}', [loop, viewer])
        rc, text = loop.wait(60)
        assert rc == 0, text
        code, vtext = viewer.interrupt()
        client.close()
    finally:
        loop.close()
        viewer.close()
    from excavator_control.analysis import load_run
    return {'out': out, 'client': client, 'code': code, 'text': vtext, 'port': port,
            'run': load_run(out / 'bag')}


def test_live_joins_a_loop_in_a_namespace(ns_run):
    assert ns_run['code'] == 0, ns_run['text']
    assert f'ws://127.0.0.1:{ns_run["port"]}' in ns_run['text']
    assert 'live: done' in ns_run['text'] and 'rejected 0 {}' in ns_run['text']
    assert ns_run['run'].namespace == '/digger7'
    check_against_bag(ns_run['client'], ns_run['run'])


@pytest.mark.parametrize('which', ['mcap', 'sqlite3 in a namespace'])
def test_live_plays_a_bag_with_a_progress_line(live_run, ns_run, tmp_path, which):
    rec = live_run if which == 'mcap' else ns_run
    port = free_port()
    p = Proc(['live', '--bag', str(rec['out'] / 'bag'), '--rate', '4', '--exit-at-end',
              '--port', str(port)] + (['--namespace', 'digger7'] if rec is ns_run else []),
             tmp_path)
    try:
        client = watch(f'ws://127.0.0.1:{port}', [p])
        rc, text = p.wait(30)
        client.close()
    finally:
        p.close()
    assert rc == 0, text
    check_against_bag(client, rec['run'])
    lines = [x for x in text.splitlines() if x.startswith('live --bag: ')]
    assert lines and lines[-1] == f'live --bag: {DURATION:.2f}/{DURATION:.2f} s (100 %) at 4x'
    sup = client.messages['/controller/supervisor'][-1][1]
    assert sup['message'] == 'RUN'


# -- the page in headless Chromium ---------------------------------------------------------
def chromium() -> str | None:
    for name in ('chromium', 'chromium-browser', 'google-chrome'):
        path = shutil.which(name)
        if path:
            return path
    return None


class Cdp:
    """Chromium's DevTools protocol over ``websockets`` (one page target)."""

    def __init__(self, browser: str, url: str, profile: Path) -> None:
        self.popen = subprocess.Popen(
            [browser, '--headless', '--no-sandbox', '--disable-gpu',
             '--disable-background-networking', '--disable-component-update',
             '--disable-sync', '--no-first-run', f'--user-data-dir={profile}',
             '--remote-debugging-port=0', '--window-size=1100,760', url],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, stdin=subprocess.DEVNULL,
            start_new_session=True)
        active = profile / 'DevToolsActivePort'
        t_end = time.monotonic() + 60
        while not active.is_file() or len(active.read_text().split()) < 2:
            if time.monotonic() > t_end or self.popen.poll() is not None:
                raise AssertionError('Chromium did not open its DevTools port')
            time.sleep(0.1)
        port = active.read_text().split()[0]
        t_end = time.monotonic() + 30
        while True:
            targets = json.loads(urllib.request.urlopen(
                f'http://127.0.0.1:{port}/json/list', timeout=5).read())
            pages = [t for t in targets if t.get('type') == 'page']
            if pages or time.monotonic() > t_end:
                break
            time.sleep(0.2)
        from websockets.sync.client import connect
        self.ws = connect(pages[0]['webSocketDebuggerUrl'], max_size=None).__enter__()
        self.n = 0

    def call(self, method: str, **params):
        self.n += 1
        self.ws.send(json.dumps({'id': self.n, 'method': method, 'params': params}))
        while True:
            msg = json.loads(self.ws.recv(timeout=30))
            if msg.get('id') == self.n:
                assert 'error' not in msg, msg
                return msg['result']

    def eval(self, expr: str):
        return self.call('Runtime.evaluate', expression=expr, returnByValue=True)['result'].get(
            'value')

    def close(self) -> None:
        try:
            self.ws.close()
        finally:
            if self.popen.poll() is None:
                os.killpg(self.popen.pid, signal.SIGKILL)
            self.popen.wait(10)


READ_DOM = '''JSON.stringify({t: document.getElementById('t').dataset.tns,
  q: [0, 1, 2].map(i => (document.getElementById('q-' + i) || {dataset: {}}).dataset.value),
  mode: document.getElementById('mode').textContent,
  conn: document.getElementById('conn').textContent})'''


def test_page_in_headless_chromium_shows_the_runs_joint_angle_and_hold_run(tmp_path):
    browser = chromium()
    if browser is None:
        pytest.skip('no Chromium found (Debian: apt-get install -y chromium; .ci/run does)')
    out, port = tmp_path / 'run', free_port()
    loop = Proc(['run', '--preset', 'paper_smc', '--no-progress', '--out', str(out), '--live',
                 str(port), '--set', 'loop.duration=4'], tmp_path)
    seen, shot = [], None
    cdp = None
    try:
        FoxgloveClient(f'ws://127.0.0.1:{port}', timeout=60.0).close()   # the server is up
        cdp = Cdp(browser, f'http://127.0.0.1:{port + 1}/',
                  Path(tempfile.mkdtemp(dir=tmp_path)))
        while loop.popen.poll() is None:
            got = cdp.eval(READ_DOM)          # None until the page has loaded
            dom = json.loads(got) if got else {}
            if dom.get('t') and all(dom['q']):
                seen.append(dom)
                if shot is None and int(dom['t']) > 3_000_000_000:
                    shot = base64.b64decode(cdp.call('Page.captureScreenshot',
                                                     format='png')['data'])
            time.sleep(0.3)
        rc, text = loop.wait(60)
    finally:
        if cdp is not None:
            cdp.close()
        loop.close()
    assert rc == 0, text
    assert seen, 'the page showed no state during the run'
    from excavator_control.analysis import load_run
    run = load_run(out / 'bag')
    index = {int(t): k for k, t in enumerate(run.t_ns)}
    answered = set(run.answered_t_ns.tolist())
    known = [dom['mode'] != 'WAITING' for dom in seen]
    # WAITING (the controller's status not yet known) only before the first RUN / HOLD
    assert sum(known) >= 0.8 * len(seen) and all(known[known.index(True):]), seen
    for dom in seen:
        k = index[int(dom['t'])]
        assert [float(v) for v in dom['q']] == run.q[k].tolist()
        if dom['mode'] != 'WAITING':
            assert dom['mode'] == ('RUN' if int(dom['t']) in answered else 'HOLD')
    assert shot is not None and shot[:8] == b'\x89PNG\r\n\x1a\n'
    dest = os.environ.get('EXCAVATOR_LIVE_SCREENSHOT')      # docs/figures/live.png
    if dest:
        Path(dest).write_bytes(shot)


@pytest.mark.parametrize('topic', ['/controller/joint_states_throttle', '/joint_states'])
def test_live_node_counts_a_malformed_state_never_shows_it_and_shows_the_next_good_one(topic):
    """The controller's throttled states, or joint_states itself where no controller
    publishes them."""
    import argparse

    import rclpy
    from sensor_msgs.msg import JointState

    from excavator_control.nodes.common import STREAM_QOS
    from excavator_control.nodes.live import make_node
    own = not rclpy.ok()
    if own:
        rclpy.init()
    node = make_node(argparse.Namespace(rate_hz=50.0), None, None)
    src = rclpy.create_node('bad_source')
    try:
        pub = src.create_publisher(JointState, topic, STREAM_QOS)
        t_end = time.monotonic() + 30
        while pub.get_subscription_count() < 1 and time.monotonic() < t_end:
            time.sleep(0.05)
            node.poll(time.monotonic())     # joint_states: read once no throttle is seen
        names = ['boom_joint', 'stick_joint', 'bucket_joint']

        def until(cond) -> None:
            t_end = time.monotonic() + 20
            while not cond() and time.monotonic() < t_end:
                time.sleep(0.03)
                node.poll(time.monotonic())
            assert cond()
        bad = JointState(name=names[:2], position=[0.1, 0.2])
        bad.header.stamp.sec = 1
        pub.publish(bad)
        until(lambda: node.rejected.get('js', 0) >= 1)
        assert node.feed.frames == 0
        nan = JointState(name=names, position=[0.1, float('nan'), 0.3])
        pub.publish(nan)
        until(lambda: node.rejected.get('js', 0) >= 2)
        good = JointState(name=names, position=[0.3, -1.0, -0.8], velocity=[0.0] * 3)
        good.header.stamp.sec = 2
        pub.publish(good)
        until(lambda: node.feed.frames == 1)
        assert node.feed.trace.points[-1] == kinematics.tip(node.feed.machine, (0.3, -1.0, -0.8))
    finally:
        src.destroy_node()
        node.tap.destroy_node()
        node.destroy_node()
        if own:
            rclpy.shutdown()
