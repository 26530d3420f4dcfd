#!/usr/bin/env python3
"""A minimal machine bridge for excavator_control: a plain rclpy node, no import of the package.

It stands for the machine: it simulates boom, stick and bucket in wall-clock time, publishes
``/joint_states`` (sensor_msgs/JointState) at ``rate`` Hz stamped with its own clock, and
applies each ``/effort_controller/commands`` (std_msgs/Float64MultiArray: boom, stick and
bucket torque [N m], in the order of ``joints``) ``delay`` s after it arrives through a
first-order lag of ``lag`` s (both 0: the moment it arrives); the command is held until the
next one (zero-order hold). Before the first command acts the arm is braked (it stays where
it is and the effort is 0), as a machine whose valves are closed; released, its torque starts
from the one that holds the arm. No command for ``watchdog`` s brakes it again (a command
timeout, as ros2_control users expect of a machine). See docs/BRIDGE.md.

    python3 examples/minimal_bridge.py --ros-args -p rate:=500.0

Parameters (``-p name:=value``):

* ``rate`` (500.0): states per second.
* ``joints`` ([boom_joint, stick_joint, bucket_joint]): the names of the arm's joints.
* ``extra_joints`` ([]): other joints of the machine (e.g. [swing_joint]), published at 0.
* ``names`` ([]): the order of the names on /joint_states ([] = joints + extra_joints).
* ``reliability`` (reliable | best_effort) and ``durability`` (volatile | transient_local):
  the QoS of the state publisher and of the command subscription.
* ``clock`` (wall: system time | steady: time since boot) and ``clock_offset`` [s]: stamps.
* ``watchdog`` [s] (0.5; 0 = none, the last torque acts for ever): no command for this long
  brakes the arm until the next one.
* ``delay`` [s] (0.0) and ``lag`` [s] (0.0): the machine's actuator, a transport delay of
  each command and a first-order lag of the torque behind it (a hydraulic machine: tens of
  ms each). The published effort is the torque that acts.
* ``pause_at`` [s after the first command, < 0: never] and ``pause_for`` [s]: no states
  for that long (the arm goes on moving), to try the controller's watchdog.
* ``initial_position`` [rad] ([0.1, -0.6, -1.2]): the pose at start, at rest.
* ``noise_q`` [rad], ``noise_qd`` [rad/s] (0.0): standard deviations of Gaussian noise on the
  published positions and velocities (a machine's sensors); ``noise_seed`` (0) seeds it.
"""
import math
import random
import sys
import time

import rclpy
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

# The machine: the excavator of Xu, Lv & Lu (2020), Section 5. Each body is a mass and a moment
# of inertia about its centre of gravity, reached from the boom pivot by segments (length,
# angle offset, joints the segment turns with): relative joint angles, z up.
A2, A3 = 5.16, 2.59
BODIES = (
    (1566.0, 14250.6, ((2.71, 0.2566, 1),)),                            # boom
    (735.0, 727.7, ((A2, 0.0, 1), (0.64, 0.3316, 2))),                  # stick
    (432.0, 224.6, ((A2, 0.0, 1), (A3, 0.0, 2), (0.65, 0.3944, 3))),    # bucket
)
GRAVITY = 9.8
MAX_STEP = 0.002            # integration step [s]


def holding(q):
    """The torque that holds the arm at rest at q: g(q)."""
    return [-x for x in _bias(q, [0.0] * 3, [0.0] * 3)[1]]


def acceleration(q, qd, tau):
    """q̈ from D(q) q̈ + c(q, q̇) + g(q) = τ (Lagrange, summed body by body)."""
    d, rhs = _bias(q, qd, tau)
    return solve(d, rhs)


def _bias(q, qd, tau):
    """D(q) and τ − c(q, q̇) − g(q)."""
    d = [[0.0] * 3 for _ in range(3)]
    rhs = list(tau)
    for mass, inertia, segments in BODIES:
        jx, jz = [0.0] * 3, [0.0] * 3       # d(centre of gravity)/dq in x and z
        ax, az = 0.0, GRAVITY               # its acceleration at q̈ = 0, plus gravity
        for length, offset, n in segments:
            phi, w = sum(q[:n]) + offset, sum(qd[:n])
            s, c = length * math.sin(phi), length * math.cos(phi)
            for j in range(n):
                jx[j] -= s
                jz[j] += c
            ax -= w * w * c
            az -= w * w * s
        turns = len(segments)               # the body turns with joints 0 .. turns - 1
        for i in range(3):
            rhs[i] -= mass * (jx[i] * ax + jz[i] * az)
            for k in range(3):
                d[i][k] += mass * (jx[i] * jx[k] + jz[i] * jz[k]) + \
                    inertia * (i < turns and k < turns)
    return d, rhs


def solve(a, b):
    """x of a x = b, 3 x 3 (Cramer's rule)."""
    def det(m):
        return (m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
                - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
                + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0]))
    return [det([[b[i] if k == j else a[i][k] for k in range(3)] for i in range(3)]) / det(a)
            for j in range(3)]


def rk4(q, qd, tau, h):
    """One Runge-Kutta step of h seconds with the torque held; returns (q, q̇)."""
    def f(x):
        return x[3:] + acceleration(x[:3], x[3:], tau)

    def plus(x, k, c):
        return [a + c * b for a, b in zip(x, k)]
    x = list(q) + list(qd)
    k1 = f(x)
    k2 = f(plus(x, k1, 0.5 * h))
    k3 = f(plus(x, k2, 0.5 * h))
    k4 = f(plus(x, k3, h))
    x = [a + h / 6.0 * (b + 2.0 * c + 2.0 * d + e) for a, b, c, d, e in zip(x, k1, k2, k3, k4)]
    return x[:3], x[3:]


class Bridge(Node):
    def __init__(self):
        super().__init__('my_machine')

        def param(name, default):
            return self.declare_parameter(name, default).value
        self.rate = param('rate', 500.0)
        self.joints = list(param('joints', ['boom_joint', 'stick_joint', 'bucket_joint']))
        extra = list(param('extra_joints', Parameter.Type.STRING_ARRAY) or [])
        self.names = list(param('names', Parameter.Type.STRING_ARRAY) or self.joints + extra)
        if sorted(self.names) != sorted(self.joints + extra):
            raise ValueError(f'names {self.names} must list joints and extra_joints once')
        reliability = param('reliability', 'reliable')
        durability = param('durability', 'volatile')
        self.clock = {'wall': time.time, 'steady': time.monotonic}[param('clock', 'wall')]
        self.offset = param('clock_offset', 0.0)
        self.watchdog = param('watchdog', 0.5)
        self.delay, self.lag = param('delay', 0.0), param('lag', 0.0)
        if not (self.delay >= 0.0 and self.lag >= 0.0 and self.watchdog >= 0.0):
            raise ValueError('delay, lag and watchdog must be >= 0 s')
        self.pause_at, self.pause_for = param('pause_at', -1.0), param('pause_for', 0.1)
        self.q = list(param('initial_position', [0.1, -0.6, -1.2]))
        self.noise = (param('noise_q', 0.0), param('noise_qd', 0.0))
        self.rng = random.Random(param('noise_seed', 0))
        self.qd = [0.0] * 3
        self.tau = None                 # the torque acting (None: braked)
        self.queue = []                 # (arrival time, command) not yet acting
        self.t = time.monotonic()       # time the state is integrated to
        self.t_first = self.t_last = None   # first and latest command
        self.published = self.applied = self.ignored = 0

        qos = QoSProfile(depth=10, reliability=ReliabilityPolicy[reliability.upper()],
                         durability=DurabilityPolicy[durability.upper()])
        self.pub = self.create_publisher(JointState, '/joint_states', qos)
        self.create_subscription(Float64MultiArray, '/effort_controller/commands',
                                 self.on_command, qos)
        self.get_logger().info(f'{self.rate:g} Hz, joints {self.names}, {reliability} '
                               f'{durability}; braked until the first command')

    def advance(self, now):
        """Integrate up to ``now``: each step under the latest command that has crossed the
        delay, through the lag (exact for the step; nothing moves while braked)."""
        dt, t = now - self.t, self.t
        self.t = now
        if dt <= 0.0:
            return
        n = math.ceil(dt / MAX_STEP)
        h = dt / n
        a = math.exp(-h / self.lag) if self.lag > 0.0 else 0.0
        for _ in range(n):
            t += h
            u = None
            while self.queue and self.queue[0][0] + self.delay <= t:
                u = self.queue.pop(0)[1]
            if u is not None:
                if self.tau is None:
                    self.get_logger().info('command: the arm is released')
                    self.tau = holding(self.q)
                self.u = u
            if self.tau is None:
                continue
            self.tau = [c + a * (y - c) for c, y in zip(self.u, self.tau)]
            self.q, self.qd = rk4(self.q, self.qd, self.tau, h)

    def on_command(self, msg):
        now = time.monotonic()
        if len(msg.data) != 3 or not all(math.isfinite(x) for x in msg.data):
            self.ignored += 1
            return
        self.advance(now)
        self.queue.append((now, list(msg.data)))
        self.t_last = now
        if self.t_first is None:
            self.t_first = now
        self.applied += 1

    def tick(self):
        now = time.monotonic()
        self.advance(now)
        if self.watchdog > 0.0 and self.tau is not None and now - self.t_last > self.watchdog:
            self.tau, self.qd, self.queue = None, [0.0] * 3, []
            self.get_logger().warning(f'no command for {self.watchdog:g} s: braked')
        if self.pause_at >= 0.0 and self.t_first is not None and \
                0.0 <= now - self.t_first - self.pause_at < self.pause_for:
            return
        sq, sqd = self.noise
        q = [x + self.rng.gauss(0.0, sq) if sq > 0.0 else x for x in self.q]
        qd = [x + self.rng.gauss(0.0, sqd) if sqd > 0.0 else x for x in self.qd]
        value = dict(zip(self.joints, zip(q, qd, self.tau or [0.0] * 3)))
        msg = JointState(name=self.names)
        ns = int(round((self.clock() + self.offset) * 1e9))
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(ns, 1_000_000_000)
        msg.position, msg.velocity, msg.effort = ([float(value.get(n, (0.0,) * 3)[i])
                                                   for n in self.names] for i in range(3))
        self.pub.publish(msg)
        self.published += 1


def main():
    rclpy.init(args=sys.argv)
    node = Bridge()
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    period, next_tick = 1.0 / node.rate, time.monotonic()
    try:
        while rclpy.ok():
            # commands are taken while waiting for the next tick (rclpy's timers fall
            # behind at 500 Hz: measured 370 ticks a second)
            executor.spin_once(timeout_sec=max(0.0, next_tick - time.monotonic()))
            now = time.monotonic()
            if now >= next_tick:
                node.tick()
                while next_tick <= now:
                    next_tick += period
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        print(f'my_machine: {node.published} states published, {node.applied} commands '
              f'applied, {node.ignored} ignored', flush=True)
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == '__main__':
    main()
