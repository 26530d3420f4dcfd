#!/usr/bin/env python3
"""Fuzz the loop's topics from outside: random messages of the right types, and random bytes.

A standalone rclpy script; it imports nothing of ``excavator_control`` (it knows the topic
contract only from its own table below). For every topic it publishes, in a seeded random
order and bounded in count and time:

* *typed* messages with random content, serialised here and published as CDR: values from
  a pool with NaN, ±inf, ±1e300, ±DBL_MAX, subnormals, −0.0 and ordinary numbers; joint names
  right, shuffled, missing, extra, duplicated, random or empty; array lengths right or random;
  stamps valid, negative (``sec < 0``), ``nanosec >= 1e9`` (up to 2^32 − 1) or far ahead;
* *raw* bytes (``publisher.publish(bytes)``): pure garbage, garbage after a valid CDR
  header, a valid message truncated, with a byte flipped, with trailing bytes, or with one
  aligned uint32 (a sequence length) overwritten by a huge value.

Each message is classified after the fact by deserialising its bytes with rclpy: a message
that does not deserialise is invalid; one that does is ``maybe_valid`` when it passes the
checks a receiver could not refuse it for (a superset of what the nodes accept; stamps in
range are counted as maybe valid although most of them are far from the loop's time):

* JointState: stamp a valid Time (sec >= 0, nanosec < 1e9); every joint of ``--joints``
  named; positions, velocities as many as names, efforts none or as many; the values of our
  joints finite;
* JointTrajectory: stamp valid; joint names exactly ``--joints`` (any order); at least one
  point; per point 3 finite positions, 0 or 3 finite velocities and accelerations; times from
  start valid durations, strictly increasing;
* Float64MultiArray: 3 finite values (what a realtime plant would apply); ``answer_like``
  counts those labelled like a controller's answer (``'answer '`` + 19 digits). The stamps
  in forged answer labels are never multiples of 1 ms, so they cannot answer a state of the
  loop;
* Bool, UInt64, String, Vector3Stamped, Clock: any message that deserialises.

``/emergency_stop`` gets a Bool ``false`` last (counted), so the run is not left stopped.

On the latched topics (transient-local, depth 1: ``/planner/joint_trajectory``,
``/controller/config``, ``/plant/config``, ``/controller/joint_trajectory``,
``/recorder/progress``) two messages are at least ``--latched-gap`` ·
``--rate`` messages and ``--latched-gap`` seconds apart: a sample that replaces the previous
one before a reader took it never reaches that reader.
Publishing raw bytes longer than a bounded type's largest CDR (Bool, UInt64, Clock) fails in
the publisher (``failed``, not sent).

With ``--discover`` the topics are taken from the ROS graph instead: every topic another node
subscribes to whose type the script can build (all but ``--exclude``), latched if one of its
subscribers is transient-local.

Before publishing, the script waits (``--wait``) until every topic has a subscriber of
another node; at the end it waits until every subscriber has acknowledged everything.

Output: the last line on stdout is ``fuzzer: done {json}`` with, per topic, ``sent``,
``raw``, ``maybe_valid``, ``answer_like`` and ``hold_like`` (commands: labelled like an answer,
or ``layout.dim[0].label == 'hold'`` in the bytes), ``failed`` (publish raised), and
``subscribers`` (seen at the start); ``graph``: every topic another node subscribed to at the
start, fuzzed or not. Exit 0, or 3 if a topic had no subscriber within
``--wait``.

Environment: ``ROS_AUTOMATIC_DISCOVERY_RANGE`` defaults to LOCALHOST and ``ROS_DOMAIN_ID`` to
201 (the caller's values are kept).

    python3 test/clients/fuzzer.py --seed 1 --count 2000 --duration 5
"""
from __future__ import annotations

import argparse
import json
import math
import os
import random
import struct
import sys
import time

os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
os.environ.setdefault('ROS_DOMAIN_ID', '201')

JOINTS = ('boom_joint', 'stick_joint', 'bucket_joint')
#: topic -> (type, latched): the topics the loop's nodes subscribe to
TOPICS = {
    '/joint_states': ('sensor_msgs/msg/JointState', False),
    '/effort_controller/commands': ('std_msgs/msg/Float64MultiArray', False),
    '/planner/joint_trajectory': ('trajectory_msgs/msg/JointTrajectory', True),
    '/emergency_stop': ('std_msgs/msg/Bool', False),
    '/controller/reference': ('sensor_msgs/msg/JointState', False),
    '/controller/sliding': ('sensor_msgs/msg/JointState', False),
    '/controller/gains': ('sensor_msgs/msg/JointState', False),
    '/plant/soil_force': ('geometry_msgs/msg/Vector3Stamped', False),
    '/controller/config': ('std_msgs/msg/String', True),
    '/plant/config': ('std_msgs/msg/String', True),
    '/controller/joint_trajectory': ('trajectory_msgs/msg/JointTrajectory', True),
}
#: also subscribed by nodes, fuzzed on request (``--topics``)
OPTIONAL = {
    '/recorder/progress': ('std_msgs/msg/UInt64', True),
    '/clock': ('rosgraph_msgs/msg/Clock', False),
}
DEFAULT_TOPICS = tuple(TOPICS)
ESTOP = '/emergency_stop'
NS = 1_000_000_000
ANSWER_PREFIX = 'answer '


class Gen:
    """Random message content from one seeded generator."""

    def __init__(self, rng: random.Random, joints: tuple[str, ...]) -> None:
        self.r = rng
        self.joints = joints

    # -- values ----------------------------------------------------------------------------
    def double(self) -> float:
        r = self.r
        k = r.random()
        if k < 0.45:
            return r.uniform(-3.0, 3.0)
        if k < 0.55:
            return r.gauss(0.0, 1e6)
        return r.choice((math.nan, math.inf, -math.inf, 1e300, -1e300, sys.float_info.max,
                         -sys.float_info.max, 5e-324, -0.0, 0.0, 1e-300, 4e9))

    def doubles(self, n: int) -> list[float]:
        if self.r.random() < 0.5:                      # mostly ordinary values
            return [self.r.uniform(-3.0, 3.0) for _ in range(n)]
        return [self.double() for _ in range(n)]

    def length(self, n: int) -> int:
        return n if self.r.random() < 0.7 else self.r.randint(0, 6)

    def text(self) -> str:
        r = self.r
        k = r.random()
        if k < 0.2:
            return ''
        if k < 0.3:
            return 'x' * r.randint(200, 5000)
        if k < 0.4:
            return ''.join(chr(r.randint(0x80, 0x2FFF)) for _ in range(r.randint(1, 20)))
        if k < 0.5:
            return r.choice(self.joints) + r.choice(('', ' ', '\t', '_'))
        return ''.join(r.choice('abcdefghijklmnopqrstuvwxyz_0123456789') for _ in
                       range(r.randint(1, 30)))

    def stamp(self) -> tuple[int, int]:
        r = self.r
        k = r.random()
        if k < 0.2:
            return r.randint(-2 ** 31, -1), r.randint(0, NS - 1)            # negative
        if k < 0.35:
            return r.randint(0, 100), r.randint(NS, 2 ** 32 - 1)           # nanosec >= 1e9
        if k < 0.45:
            return 2 ** 31 - 1, r.choice((NS - 1, 2 ** 32 - 1))            # the largest
        if k < 0.6:
            return r.randint(10 ** 4, 2 ** 31 - 1), r.randint(0, NS - 1)   # far ahead
        if k < 0.65:
            return 0, 0
        return r.randint(0, 100), r.randint(0, NS - 1)                     # in range

    def names(self) -> list[str]:
        r = self.r
        j = list(self.joints)
        k = r.random()
        if k < 0.3:
            return j
        if k < 0.45:
            r.shuffle(j)
            return j
        if k < 0.55:
            del j[r.randrange(len(j))]
            return j
        if k < 0.65:
            j.insert(r.randint(0, len(j)), r.choice(('swing_joint', self.text())))
            return j
        if k < 0.75:
            j[r.randrange(len(j))] = r.choice(self.joints)                 # a duplicate
            return j
        if k < 0.8:
            return []
        return [self.text() for _ in range(r.randint(1, 5))]

    # -- messages --------------------------------------------------------------------------
    def set_stamp(self, header) -> None:
        header.stamp.sec, header.stamp.nanosec = self.stamp()
        if self.r.random() < 0.1:
            header.frame_id = self.text()

    def joint_state(self, cls):
        m = cls()
        self.set_stamp(m.header)
        m.name = self.names()
        n = len(m.name)
        m.position = self.doubles(self.length(n))
        m.velocity = self.doubles(self.length(n))
        m.effort = self.doubles(self.r.choice((0, n, self.r.randint(0, 6))))
        return m

    def float64_array(self, cls):
        from std_msgs.msg import MultiArrayDimension
        r = self.r
        m = cls()
        m.data = self.doubles(3 if r.random() < 0.6 else r.randint(0, 8))
        k = r.random()
        if k < 0.5:
            dims = []
        elif k < 0.65:
            dims = [MultiArrayDimension(label='hold', size=3, stride=3)]
        elif k < 0.8:
            # a forged answer label: never a multiple of 1 ms (no state of a loop has it)
            t = r.randint(0, 10 ** 11) * 1_000_000 + r.randint(1, 999_999)
            dims = [MultiArrayDimension(label=f'{ANSWER_PREFIX}{t:019d}', size=3, stride=3)]
        elif k < 0.9:
            dims = [MultiArrayDimension(label=ANSWER_PREFIX + r.choice(('', '-1', 'x' * 19,
                                                                        '9' * 30)),
                                        size=3, stride=3)]
        else:
            dims = [MultiArrayDimension(label=self.text(), size=r.randint(0, 2 ** 32 - 1),
                                        stride=r.randint(0, 2 ** 32 - 1))
                    for _ in range(r.randint(1, 4))]
        m.layout.dim = dims
        m.layout.data_offset = 0 if r.random() < 0.8 else r.randint(0, 2 ** 32 - 1)
        return m

    def joint_trajectory(self, cls):
        from trajectory_msgs.msg import JointTrajectoryPoint
        r = self.r
        m = cls()
        self.set_stamp(m.header)
        m.joint_names = self.names()
        n = len(m.joint_names)
        pts = []
        t = 0
        for _ in range(r.choice((0, 1, 2, 2, 3, r.randint(4, 40)))):
            p = JointTrajectoryPoint()
            p.positions = self.doubles(self.length(n))
            p.velocities = self.doubles(r.choice((0, n, self.length(n))))
            p.accelerations = self.doubles(r.choice((0, n, self.length(n))))
            if r.random() < 0.1:
                p.effort = self.doubles(r.randint(0, 4))
            if r.random() < 0.8:
                t += r.randint(1, 5 * NS)
            else:
                t = r.randint(-3 * NS, 5 * NS)
            sec, nsec = divmod(t, NS)
            if r.random() < 0.1:
                sec, nsec = r.randint(-2 ** 31, 2 ** 31 - 1), r.randint(0, 2 ** 32 - 1)
            p.time_from_start.sec = max(-2 ** 31, min(2 ** 31 - 1, sec))
            p.time_from_start.nanosec = nsec
            pts.append(p)
        m.points = pts
        return m

    def vector3_stamped(self, cls):
        m = cls()
        self.set_stamp(m.header)
        m.vector.x, m.vector.y, m.vector.z = self.doubles(3)
        return m

    def bool_(self, cls):
        return cls(data=self.r.random() < 0.3)

    def uint64(self, cls):
        return cls(data=self.r.choice((0, 1, 2 ** 64 - 1, self.r.randint(0, 2 ** 64 - 1),
                                       self.r.randint(0, 10 ** 5))))

    def string(self, cls):
        return cls(data=self.text())

    def clock(self, cls):
        m = cls()
        m.clock.sec, m.clock.nanosec = self.stamp()
        return m

    # -- raw bytes -------------------------------------------------------------------------
    def garbage(self, valid: bytes) -> bytes:
        r = self.r
        k = r.random()
        if k < 0.15:
            return bytes(r.getrandbits(8) for _ in range(r.randint(1, 256)))
        if k < 0.3:
            return b'\x00\x01\x00\x00' + bytes(r.getrandbits(8) for _ in range(r.randint(0, 64)))
        if k < 0.5 and len(valid) > 5:
            return valid[:r.randint(1, len(valid) - 1)]                     # truncated
        if k < 0.65 and len(valid) > 4:
            b = bytearray(valid)
            i = r.randrange(4, len(b))
            b[i] ^= 1 << r.randrange(8)                                      # a bit flipped
            return bytes(b)
        if k < 0.75:
            return valid + bytes(r.getrandbits(8) for _ in range(r.randint(1, 32)))
        if len(valid) >= 12:
            b = bytearray(valid)
            i = 4 + 4 * r.randrange((len(b) - 8) // 4)
            b[i:i + 4] = struct.pack('<I', r.choice((2 ** 32 - 1, 2 ** 31, 10 ** 6,
                                                     r.randint(7, 2 ** 32 - 1))))
            return bytes(b)
        return bytes(r.getrandbits(8) for _ in range(r.randint(1, 16)))


BUILDERS = {
    'sensor_msgs/msg/JointState': Gen.joint_state,
    'std_msgs/msg/Float64MultiArray': Gen.float64_array,
    'trajectory_msgs/msg/JointTrajectory': Gen.joint_trajectory,
    'geometry_msgs/msg/Vector3Stamped': Gen.vector3_stamped,
    'std_msgs/msg/Bool': Gen.bool_,
    'std_msgs/msg/UInt64': Gen.uint64,
    'std_msgs/msg/String': Gen.string,
    'rosgraph_msgs/msg/Clock': Gen.clock,
}


# -- classification ----------------------------------------------------------------------------
def valid_time(stamp) -> bool:
    return stamp.sec >= 0 and stamp.nanosec < NS


def finite(values) -> bool:
    return all(math.isfinite(x) for x in values)


def maybe_valid(msgtype: str, msg, joints: tuple[str, ...]) -> bool:
    """True unless a receiver must refuse ``msg`` (see the module docstring)."""
    if msgtype == 'sensor_msgs/msg/JointState':
        names = list(msg.name)
        n = len(names)
        if not valid_time(msg.header.stamp) or any(j not in names for j in joints):
            return False
        if len(msg.position) != n or len(msg.velocity) != n or len(msg.effort) not in (0, n):
            return False
        ours = [i for i, name in enumerate(names) if name in joints]
        cols = [msg.position, msg.velocity] + ([msg.effort] if len(msg.effort) else [])
        return all(finite([c[i] for i in ours]) for c in cols)
    if msgtype == 'trajectory_msgs/msg/JointTrajectory':
        if not valid_time(msg.header.stamp) or sorted(msg.joint_names) != sorted(joints) \
                or not msg.points:
            return False
        last = None
        for p in msg.points:
            if len(p.positions) != 3 or len(p.velocities) not in (0, 3) or \
                    len(p.accelerations) not in (0, 3):
                return False
            if not finite(list(p.positions) + list(p.velocities) + list(p.accelerations)):
                return False
            d = p.time_from_start
            if d.nanosec >= NS:
                return False
            t = d.sec * NS + d.nanosec
            if last is not None and t <= last:
                return False
            last = t
        return True
    if msgtype == 'std_msgs/msg/Float64MultiArray':
        return len(msg.data) == 3 and finite(msg.data)
    return True


def hold_like(data: bytes) -> bool:
    """The CDR says ``layout.dim[0].label == 'hold'`` (the controller's HOLD output label),
    whatever follows."""
    if len(data) < 17 or data[0] != 0 or data[1] not in (0, 1):
        return False
    fmt = '<I' if data[1] == 1 else '>I'
    return (struct.unpack_from(fmt, data, 4)[0] >= 1 and struct.unpack_from(fmt, data, 8)[0] == 5
            and data[12:17] == b'hold\x00')


def answer_like(msg) -> bool:
    dims = list(msg.layout.dim)
    if not dims:
        return False
    label = dims[0].label
    return label.startswith(ANSWER_PREFIX) and len(label) == len(ANSWER_PREFIX) + 19 and \
        label[len(ANSWER_PREFIX):].isdigit()


# -- main ------------------------------------------------------------------------------------
def get_message(msgtype: str):
    """The rclpy message class of 'pkg/msg/Name'."""
    import importlib
    pkg, kind, name = msgtype.split('/')
    return getattr(importlib.import_module(f'{pkg}.{kind}'), name)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument('--seed', type=int, default=0)
    p.add_argument('--count', type=int, default=1000, help='messages in all (default 1000)')
    p.add_argument('--duration', type=float, default=10.0,
                   help='stop publishing after this many seconds (default 10)')
    p.add_argument('--rate', type=float, default=500.0,
                   help='messages per second in all (default 500; 0 = as fast as possible)')
    p.add_argument('--raw', type=float, default=0.3, help='share of raw byte messages (0.3)')
    p.add_argument('--topics', nargs='+', default=list(DEFAULT_TOPICS),
                   help=f'topics (default: {" ".join(DEFAULT_TOPICS)}; also: '
                   f'{" ".join(OPTIONAL)})')
    p.add_argument('--discover', action='store_true',
                   help='fuzz every topic some other node subscribes to (from the ROS graph) '
                   'whose type this script can build, instead of --topics; latched if a '
                   'subscriber is transient-local')
    p.add_argument('--exclude', nargs='*', default=['/clock', '/parameter_events', '/rosout'],
                   help='with --discover: topics left out (default /clock /parameter_events '
                   '/rosout)')
    p.add_argument('--suffix', default='',
                   help="with --discover: only topics whose name ends with this (e.g. "
                   "'/progress')")
    p.add_argument('--joints', nargs='+', default=list(JOINTS))
    p.add_argument('--wait', type=float, default=20.0,
                   help='wait this long for a subscriber on every topic (default 20 s)')
    p.add_argument('--latched-gap', type=float, default=0.1,
                   help='at least this long between two messages on a latched topic '
                   '(depth 1; default 0.1 s)')
    p.add_argument('--ack-timeout', type=float, default=10.0)
    p.add_argument('--node-name', default='fuzzer')
    args = p.parse_args(argv)
    unknown = [t for t in args.topics if t not in TOPICS and t not in OPTIONAL]
    if unknown and not args.discover:
        p.error(f'unknown topics {unknown}')
    return args


def discover(node, exclude: list[str], settle: float, suffix: str = '') -> tuple[dict, list[str]]:
    """Topics other nodes subscribe to with a type in :data:`BUILDERS`: (table, names). The
    graph is read until it has not changed for 1 s (at most ``settle`` s)."""
    from rclpy.qos import DurabilityPolicy
    me = node.get_name()
    found: dict = {}
    t_end = time.monotonic() + settle
    t_same = time.monotonic()
    while time.monotonic() < t_end and time.monotonic() - t_same < 1.0:
        now = {}
        for name, types in node.get_topic_names_and_types():
            if name in exclude or types[0] not in BUILDERS or not name.endswith(suffix):
                continue
            subs = [i for i in node.get_subscriptions_info_by_topic(name) if i.node_name != me]
            if subs:
                now[name] = (types[0], any(i.qos_profile.durability ==
                                           DurabilityPolicy.TRANSIENT_LOCAL for i in subs))
        if now != found:
            found, t_same = now, time.monotonic()
        time.sleep(0.1)
    return found, sorted(found)


def qos(latched: bool):
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1 if latched else 1000,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL if latched
                      else DurabilityPolicy.VOLATILE)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    import rclpy
    from rclpy.duration import Duration
    from rclpy.serialization import deserialize_message, serialize_message
    table = {**TOPICS, **OPTIONAL}
    joints = tuple(args.joints)
    rng = random.Random(args.seed)
    gen = Gen(rng, joints)
    rclpy.init()
    node = rclpy.create_node(args.node_name)
    me = node.get_name()
    if args.discover:
        table, args.topics = discover(node, args.exclude, args.wait, args.suffix)
    pubs, classes = {}, {}
    for topic in args.topics:
        msgtype, latched = table[topic]
        classes[topic] = get_message(msgtype)
        pubs[topic] = node.create_publisher(classes[topic], topic, qos(latched))
    stats = {t: {'sent': 0, 'raw': 0, 'maybe_valid': 0, 'failed': 0, 'subscribers': 0}
             for t in args.topics}
    for t in args.topics:
        if table[t][0] == 'std_msgs/msg/Float64MultiArray':
            stats[t]['answer_like'] = 0
            stats[t]['hold_like'] = 0

    def others(topic: str) -> int:
        return sum(i.node_name != me for i in node.get_subscriptions_info_by_topic(topic))
    t_end = time.monotonic() + args.wait
    while True:
        missing = [t for t in args.topics if others(t) == 0 or
                   pubs[t].get_subscription_count() < others(t)]
        if not missing:
            break
        if time.monotonic() > t_end:
            print(f'fuzzer: no subscriber within {args.wait} s on {missing}', flush=True)
            node.destroy_node()
            rclpy.try_shutdown()
            return 3
        time.sleep(0.05)
    for t in args.topics:
        stats[t]['subscribers'] = others(t)
    # what the other nodes subscribe to (any type), for the caller to compare with --topics
    graph = sorted(name for name, _ in node.get_topic_names_and_types() if others(name))
    topics = list(args.topics)
    t0 = time.monotonic()
    t_stop = t0 + args.duration
    period = 1.0 / args.rate if args.rate > 0 else 0.0
    sent = 0

    def publish(topic: str, data: bytes, raw: bool) -> None:
        msgtype = table[topic][0]
        st = stats[topic]
        try:
            pubs[topic].publish(data)
        except Exception as exc:  # noqa: BLE001 - e.g. an empty payload
            st['failed'] += 1
            if st['failed'] <= 3:
                print(f'fuzzer: publish on {topic} failed: {type(exc).__name__}: {exc}',
                      flush=True)
            return
        st['sent'] += 1
        st['raw'] += raw
        if 'hold_like' in st and hold_like(data):
            st['hold_like'] += 1
        try:
            msg = deserialize_message(data, classes[topic])
        except Exception:  # noqa: BLE001 - not a message of this type: invalid
            return
        if maybe_valid(msgtype, msg, joints):
            st['maybe_valid'] += 1
        if 'answer_like' in st and answer_like(msg):
            st['answer_like'] += 1

    # depth 1: a message that replaces the last one before a reader took it never reaches
    # that reader's callback; a latched topic gets at most one of every `spacing` messages
    # (counted in messages, not time, so the content depends on the seed only)
    spacing = max(1, round(args.latched_gap * args.rate)) if args.rate > 0 else 1
    last_latched = {t: -spacing for t in topics if table[t][1]}
    volatile = [t for t in topics if t not in last_latched] or topics
    last_wall: dict[str, float] = {}
    while sent < args.count and time.monotonic() < t_stop:
        topic = rng.choice(topics)
        if topic in last_latched:
            if sent - last_latched[topic] < spacing:
                topic = rng.choice(volatile)
            else:
                last_latched[topic] = sent
                # and in wall time (the rate catches up after a stall of this process)
                time.sleep(max(0.0, last_wall.get(topic, 0.0) + args.latched_gap -
                               time.monotonic()))
                last_wall[topic] = time.monotonic()
        msgtype = table[topic][0]
        valid = serialize_message(BUILDERS[msgtype](gen, classes[topic]))
        raw = rng.random() < args.raw
        publish(topic, gen.garbage(valid) if raw else valid, raw)
        sent += 1
        if period:
            delay = t0 + sent * period - time.monotonic()
            if delay > 0:
                time.sleep(delay)
    if ESTOP in pubs:
        publish(ESTOP, serialize_message(classes[ESTOP](data=False)), False)
    acked = True
    t_ack = time.monotonic() + args.ack_timeout
    for topic, pub in pubs.items():
        left = max(0.0, t_ack - time.monotonic())
        acked = pub.wait_for_all_acked(Duration(nanoseconds=int(left * 1e9))) and acked
    out = {'seed': args.seed, 'sent': sum(s['sent'] for s in stats.values()),
           'latched': sorted(t for t in args.topics if table[t][1]), 'graph': graph,
           'publish_s': round(time.monotonic() - t0, 3), 'acked': acked, 'topics': stats}
    print('fuzzer: done ' + json.dumps(out), flush=True)
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


if __name__ == '__main__':
    sys.exit(main())
