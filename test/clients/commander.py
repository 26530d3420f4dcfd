#!/usr/bin/env python3
"""A third-party commander of the machine: a plain rclpy node, no import of the package.

It creates a publisher of ``effort_controller/commands`` (std_msgs/Float64MultiArray,
reliable, volatile) so the graph lists it, waits ``--delay`` s, then publishes ``--torque``
(unlabelled) at ``--rate`` Hz (0: nothing, the publisher only) for ``--duration`` s, and
leaves the graph (its node destroyed) printing ``commander: done {json}``.

    python3 test/clients/commander.py [--name rogue] [--duration 2] [--rate 0]
        [--torque 0 0 0] [--delay 0]

Environment: ``ROS_AUTOMATIC_DISCOVERY_RANGE`` defaults to LOCALHOST (the caller's kept).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--name', default='rogue')
    ap.add_argument('--duration', type=float, default=2.0)
    ap.add_argument('--rate', type=float, default=0.0)
    ap.add_argument('--torque', type=float, nargs=3, default=[0.0, 0.0, 0.0])
    ap.add_argument('--delay', type=float, default=0.0)
    args = ap.parse_args(argv)
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    import rclpy
    from std_msgs.msg import Float64MultiArray
    rclpy.init()
    node = rclpy.create_node(args.name)
    pub = node.create_publisher(Float64MultiArray, 'effort_controller/commands', 10)
    t_on = time.monotonic()
    print(f'commander: on the graph as {node.get_fully_qualified_name()}', flush=True)
    time.sleep(args.delay)
    cmd, n = Float64MultiArray(data=list(args.torque)), 0
    t0 = time.monotonic()
    while time.monotonic() < t0 + args.duration:
        if args.rate > 0:
            pub.publish(cmd)
            n += 1
            time.sleep(max(0.0, t0 + n / args.rate - time.monotonic()))
        else:
            time.sleep(0.01)
    on_s = time.monotonic() - t_on
    node.destroy_node()
    rclpy.shutdown()
    done = {'node': f'/{args.name}', 'published': n, 'on_graph_s': on_s}
    print('commander: done ' + json.dumps(done), flush=True)
    return 0


if __name__ == '__main__':
    sys.exit(main())
