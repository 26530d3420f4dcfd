#!/usr/bin/env python3
"""Replay a rosbag2 bag onto DDS with the QoS it was recorded with.

A standalone script: it reads the bag with the ``rosbags`` reader only (no
``excavator_control``), and publishes each message's CDR as it is
(``publisher.publish(bytes)``), in log-time order, on a publisher per topic whose QoS is the
first profile of that topic's ``offered_qos_profiles`` in ``metadata.yaml`` (history, depth,
reliability, durability). A topic without recorded profiles gets the rclpy default
(reliable, volatile, depth 10) and is listed as ``default_qos`` in the report: then a late
subscriber of a latched topic gets nothing.

After publishing, the script stays alive for ``--linger`` seconds (default: until SIGINT or
SIGTERM), so transient-local samples stay available to subscribers that start later.

Output: ``replay: published {json}`` once everything is published (per topic: messages,
the QoS used), ``replay: done`` at exit.

    python3 test/clients/replay.py BAG [--topics T ...] [--rate 1.0] [--linger S]

Environment: ``ROS_AUTOMATIC_DISCOVERY_RANGE`` defaults to LOCALHOST and ``ROS_DOMAIN_ID`` to
202 (the caller's values are kept).
"""
from __future__ import annotations

import argparse
import importlib
import json
import os
import signal
import sys
import time
from pathlib import Path

os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
os.environ.setdefault('ROS_DOMAIN_ID', '202')


def get_message(msgtype: str):
    pkg, kind, name = msgtype.split('/')
    return getattr(importlib.import_module(f'{pkg}.{kind}'), name)


def rclpy_qos(profiles) -> tuple[object, dict | None]:
    """rclpy QoSProfile of the first recorded profile (rosbags ``Qos``), and its description;
    (rclpy's default, None) without one."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    if not profiles:
        return QoSProfile(depth=10), None
    q = profiles[0]
    history = {'KEEP_ALL': HistoryPolicy.KEEP_ALL}.get(q.history.name, HistoryPolicy.KEEP_LAST)
    reliability = {'BEST_EFFORT': ReliabilityPolicy.BEST_EFFORT}.get(
        q.reliability.name, ReliabilityPolicy.RELIABLE)
    durability = {'TRANSIENT_LOCAL': DurabilityPolicy.TRANSIENT_LOCAL}.get(
        q.durability.name, DurabilityPolicy.VOLATILE)
    depth = max(1, int(q.depth))
    desc = {'history': history.name.lower(), 'depth': depth,
            'reliability': reliability.name.lower(), 'durability': durability.name.lower()}
    return QoSProfile(history=history, depth=depth, reliability=reliability,
                      durability=durability), desc


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument('bag', type=Path)
    p.add_argument('--topics', nargs='+', default=None, help='only these topics')
    p.add_argument('--rate', type=float, default=0.0,
                   help='pace by log time at this speed (1.0 = as recorded; 0 = at once)')
    p.add_argument('--linger', type=float, default=None,
                   help='seconds to stay alive after publishing (default: until a signal)')
    p.add_argument('--wait', type=float, default=0.0,
                   help='wait up to this long for a subscriber of every topic before publishing')
    args = p.parse_args(argv)
    from rosbags.rosbag2 import Reader
    import rclpy
    from rclpy.signals import SignalHandlerOptions
    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    signal.signal(signal.SIGINT, lambda *_: stop.append(1))
    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node('replay')
    report: dict[str, dict] = {}
    with Reader(args.bag) as reader:
        conns = [c for c in reader.connections if args.topics is None or c.topic in args.topics]
        pubs = {}
        for c in conns:
            if c.topic in pubs:
                continue
            qos, desc = rclpy_qos(getattr(c.ext, 'offered_qos_profiles', None))
            pubs[c.topic] = node.create_publisher(get_message(c.msgtype), c.topic, qos)
            report[c.topic] = {'type': c.msgtype, 'qos': desc, 'messages': 0}
        t_end = time.monotonic() + args.wait
        while time.monotonic() < t_end and any(pub.get_subscription_count() == 0
                                               for pub in pubs.values()):
            time.sleep(0.05)
        t0 = time.monotonic()
        first = None
        for conn, t_ns, data in reader.messages(connections=conns):
            if stop:
                break
            if args.rate > 0:
                first = t_ns if first is None else first
                delay = t0 + (t_ns - first) / 1e9 / args.rate - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
            pubs[conn.topic].publish(bytes(data))
            report[conn.topic]['messages'] += 1
    default = sorted(t for t, r in report.items() if r['qos'] is None)
    print('replay: published ' + json.dumps({'topics': report, 'default_qos': default,
                                             'publish_s': round(time.monotonic() - t0, 3)}),
          flush=True)
    t_quit = None if args.linger is None else time.monotonic() + args.linger
    while not stop and (t_quit is None or time.monotonic() < t_quit):
        time.sleep(0.05)
    node.destroy_node()
    rclpy.try_shutdown()
    print('replay: done', flush=True)
    return 0


if __name__ == '__main__':
    sys.exit(main())
