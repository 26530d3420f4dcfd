"""One live view frame to both outputs: the live node (DDS) and the bag player hand it the
state of one instant (already decimated) and the run's slow facts (machine, plan, status);
the Foxglove channels and the page's events are built here, only for outputs someone
watches. No rclpy.
"""
from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from ..core import liveview
from ..core.params import MachineParams
from . import live_out as lo


class Feed:
    """Builds and sends the frames (``fox``: :class:`live_out.FoxgloveOut`, ``page``:
    :class:`live_page.PageOut`; either may be None)."""

    def __init__(self, fox: Any, page: Any, machine: MachineParams | None = None) -> None:
        self.fox, self.page = fox, page
        self.machine = machine or MachineParams()
        self.trace = liveview.Trace()
        self.trace_text = lo.TraceText(self.trace)
        self.plan: list[tuple[float, float]] = []
        self.scene_rate = liveview.Decimator(1.0 / lo.SCENE_HZ)
        # the server's time: 10 a second (broadcast_time blocked 7 ms a call, measured: profile
        # of a watched run, load 12)
        self.time_rate = liveview.Decimator(0.1)
        self.status_msg: dict[str, Any] = {'mode': 'WAITING', 'reason': '', 'lifecycle': ''}
        self.frames = 0
        if fox is not None:
            fox.log('/robot_description', {'data': lo.urdf_text()}, 0, latch=True)

    def set_machine(self, machine: MachineParams) -> None:
        self.machine = machine

    def set_plan(self, positions: np.ndarray, t_ns: int = 0) -> None:
        """The planned joint positions (rows boom, stick, bucket): the tip's planned line."""
        self.plan = liveview.plan_line(self.machine, positions)
        if self.fox is not None:
            self.fox.log('/arm', lo.plan_scene(t_ns, self.plan), t_ns, latch=True)
        if self.page is not None:
            self.page.publish('plan', {'points': self.plan}, latch=True)

    def status(self, t_ns: int, mode: str, reason: str = '', lifecycle: str = '') -> None:
        """HOLD / RUN (or WAITING), its reason and the controller's lifecycle state."""
        new = {'mode': mode, 'reason': reason, 'lifecycle': lifecycle}
        if new == self.status_msg:
            return
        self.status_msg = new
        if self.fox is not None:
            text = mode + (f': {reason}' if reason else '')
            level = 0 if mode == 'RUN' else 1 if mode == 'WAITING' else 2
            self.fox.log('/controller/supervisor', {
                'level': level, 'name': 'controller: supervisor', 'message': text,
                'hardware_id': '', 'values': [{'key': k, 'value': v} for k, v in new.items()]},
                t_ns, latch=True)
            if lifecycle:
                self.fox.log('/controller/lifecycle_state', {
                    'id': lo.LIFECYCLE_IDS.get(lifecycle, 0), 'label': lifecycle}, t_ns,
                    latch=True)
        if self.page is not None:
            self.page.publish('status', new, latch=True)

    def diagnostics(self, msg: dict[str, Any], t_ns: int) -> None:
        if self.fox is not None:
            self.fox.log('/diagnostics', msg, t_ns)

    def frame(self, now: float, t_ns: int, names: Sequence[str], q: Sequence[float],
              qd: Sequence[float], ref: Sequence[float] | None = None,
              qd_ref: Sequence[float] | None = None, tau: Sequence[float] | None = None,
              soil: Sequence[float] | None = None) -> None:
        """The state at ``t_ns`` (and the reference, torque and soil force of that state,
        where known); ``now``: wall time in s, for the scene's rate."""
        self.frames += 1
        q = [float(x) for x in q]
        arm = liveview.arm_points(self.machine, q)
        tip = arm[-1]
        if self.trace.add(t_ns, tip) and self.page is not None:
            self.page.publish('reset', {'t_ns': t_ns})
        err = ([float(a) - b for a, b in zip(ref, q)] if ref is not None else None)
        fox = self.fox
        if fox is not None:
            if self.time_rate.due(now):
                fox.time(t_ns)
            want = fox.wanted               # a message nobody subscribed to is not built
            if want('/joint_states'):
                fox.log('/joint_states', lo.joint_state(t_ns, names, q, qd), t_ns)
            if want('/tf'):
                fox.log('/tf', lo.frame_transforms(t_ns, liveview.frame_transforms(
                    self.machine, q)), t_ns)
            if ref is not None and want('/controller/reference'):
                fox.log('/controller/reference',
                        lo.joint_state(t_ns, names, ref, () if qd_ref is None else qd_ref), t_ns)
            if ref is not None and want('/tracking_error'):
                derr = ([float(a) - b for a, b in zip(qd_ref, qd)] if qd_ref is not None
                        else ())
                fox.log('/tracking_error', lo.joint_state(t_ns, names, err or (), derr), t_ns)
            if tau is not None and want('/torque'):
                fox.log('/torque', lo.joint_state(t_ns, names, effort=tau), t_ns)
            if soil is not None and want('/plant/soil_force'):
                fox.log('/plant/soil_force', {
                    'header': {'stamp': lo.ros_time(t_ns), 'frame_id': liveview.FIXED_FRAME},
                    'vector': dict(zip('xyz', (lo._num(v) for v in soil)))}, t_ns)
            if self.scene_rate.due(now) and fox.wanted('/arm'):
                fox.log('/arm', lo.scene_update(t_ns, arm, self.trace_text.text(tip), soil),
                        t_ns)
            fox.resend_latched()
        if self.page is not None and self.page.wanted():
            def nums(v: Sequence[float] | None) -> list | None:
                return None if v is None else [lo._num(float(x)) for x in v]
            self.page.publish('frame', {
                't_ns': int(t_ns), 'names': list(names), 'q': nums(q), 'ref': nums(ref),
                'err': nums(err), 'tau': nums(tau), 'soil': nums(soil), 'arm': arm,
                'mode': self.status_msg['mode']})
