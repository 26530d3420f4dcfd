"""Planner node: the straight-line digging task as ``planner/joint_trajectory`` (latched, so a
controller started later still gets it), planned at start-up (an unreachable task is a
parameter error: exit 2 with the reason) and again on every change of a task or machine
parameter. Parameters: the shared sections, the task without prefix, ``joints``.
"""
from __future__ import annotations

import sys
import time

from ..core import interfaces as itf
from ..core.params import ParameterError
from .ros_params import DEFAULT_JOINTS, RosParams, declare_extra, warn_unknown_overrides
from ..core.trajectory import plan
from ..messages.codec import encode_trajectory
from .common import LATCHED_QOS, Diagnostics, LoopNode, run_node


class PlannerNode(LoopNode):
    def __init__(self, node_name: str = 'planner', **node_kwargs) -> None:
        super().__init__(node_name, **node_kwargs)
        from trajectory_msgs.msg import JointTrajectory
        self.params = RosParams.for_node(self, 'planner')
        values = self.params.declare()
        joints = tuple(declare_extra(
            self, 'joints', DEFAULT_JOINTS,
            'names of the trajectory columns for boom, stick, bucket (the controller joints)'))
        if len(joints) != 3 or len(set(joints)) != 3 or not all(joints):
            raise ParameterError(f'joints: expected 3 distinct names, got {list(joints)}')
        self.joints = joints
        self.pub = self.create_publisher(JointTrajectory, itf.TRAJECTORY, LATCHED_QOS)
        self.diag = Diagnostics(self)
        self.published = 0
        self.plan = self._make_plan(values['machine'], values['planner'])
        self._publish()
        self.params.enable_updates(self._apply)
        warn_unknown_overrides(self)

    def _make_plan(self, machine, task):
        try:
            return plan(machine, task, self.joints)
        except ValueError as exc:            # UnreachableError, point_period mismatch
            raise ParameterError(f'planner: {exc}') from None

    def _publish(self) -> None:
        t0 = time.perf_counter()
        self.pub.publish(encode_trajectory(self.plan.trajectory))
        self.published += 1
        traj = self.plan.trajectory
        err = ', '.join(f'{j} {e:.3g}' for j, e in zip(self.joints, self.plan.fit_error))
        self.get_logger().info(
            f'published trajectory {self.published}: {len(traj.times_ns)} points over '
            f'{itf.ns_seconds(traj.times_ns[-1]):g} s from t = {itf.ns_seconds(traj.start_ns):g} s'
            f' (fit error [rad]: {err}; {1e3 * (time.perf_counter() - t0):.1f} ms)')

    def _apply(self, new: dict) -> None:
        if 'machine' in new or 'planner' in new:
            vals = self.params.values
            self.plan = self._make_plan(new.get('machine', vals['machine']),
                                        new.get('planner', vals['planner']))
            self._publish()

    def poll(self, now: float) -> float:
        if self.diag.due(now):
            traj = self.plan.trajectory
            self.diag.publish(now, f'{self.published} trajectories published', {
                'trajectories_published': self.published,
                'points': len(traj.times_ns),
                'fit_error_max_rad': float(max(self.plan.fit_error)),
                'reference': self.plan.task.reference,
            })
        return max(0.0, self.diag.next - now)


def main(argv: list[str] | None = None) -> int:
    return run_node(PlannerNode, 'planner', argv)


if __name__ == '__main__':
    sys.exit(main())
