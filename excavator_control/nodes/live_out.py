"""The live view's outputs: a Foxglove WebSocket server (foxglove-sdk) and the browser
page's event stream, fed the same frames by the live node or the bag player.

Every channel is JSON with a JSON schema named after a ROS 2 message type or a Foxglove
well-known schema, so the Foxglove app shows it without configuration (docs/LIVE.md lists
the channels). Nothing here blocks: the SDK queues per client and drops for a slow one; the
page's clients have a bounded queue each (:mod:`live_page`).
"""
from __future__ import annotations

import json
import math
import threading
from collections import deque
from itertools import islice
from pathlib import Path
from typing import Any, Sequence

from ..core.liveview import FIXED_FRAME, Trace

NUM, INT, STR, BOOL = ({'type': 'number'}, {'type': 'integer'}, {'type': 'string'},
                       {'type': 'boolean'})


def _obj(**props: Any) -> dict[str, Any]:
    return {'type': 'object', 'properties': props}


def _arr(item: dict[str, Any]) -> dict[str, Any]:
    return {'type': 'array', 'items': item}


ROS_TIME, FG_TIME = _obj(sec=INT, nanosec=INT), _obj(sec=INT, nsec=INT)
VEC3, QUAT = _obj(x=NUM, y=NUM, z=NUM), _obj(x=NUM, y=NUM, z=NUM, w=NUM)
COLOR, POSE = _obj(r=NUM, g=NUM, b=NUM, a=NUM), _obj(position=VEC3, orientation=QUAT)
HEADER = _obj(stamp=ROS_TIME, frame_id=STR)
KEY_VALUE = _obj(key=STR, value=STR)
DIAG_STATUS = _obj(level=INT, name=STR, message=STR, hardware_id=STR, values=_arr(KEY_VALUE))
LINE = _obj(type=INT, pose=POSE, thickness=NUM, scale_invariant=BOOL, points=_arr(VEC3),
            color=COLOR, colors=_arr(COLOR), indices=_arr(INT))
ARROW = _obj(pose=POSE, shaft_length=NUM, shaft_diameter=NUM, head_length=NUM,
             head_diameter=NUM, color=COLOR)
TEXT = _obj(pose=POSE, billboard=BOOL, font_size=NUM, scale_invariant=BOOL, color=COLOR,
            text=STR)
ENTITY = _obj(timestamp=FG_TIME, frame_id=STR, id=STR, lifetime=FG_TIME, frame_locked=BOOL,
              metadata=_arr(KEY_VALUE), arrows=_arr(ARROW), cubes=_arr(_obj()),
              spheres=_arr(_obj()), cylinders=_arr(_obj()), lines=_arr(LINE),
              triangles=_arr(_obj()), texts=_arr(TEXT), models=_arr(_obj()))
SCHEMAS: dict[str, dict[str, Any]] = {
    'sensor_msgs/msg/JointState': _obj(header=HEADER, name=_arr(STR), position=_arr(NUM),
                                       velocity=_arr(NUM), effort=_arr(NUM)),
    'geometry_msgs/msg/Vector3Stamped': _obj(header=HEADER, vector=VEC3),
    'diagnostic_msgs/msg/DiagnosticArray': _obj(header=HEADER, status=_arr(DIAG_STATUS)),
    'diagnostic_msgs/msg/DiagnosticStatus': DIAG_STATUS,
    'lifecycle_msgs/msg/State': _obj(id=INT, label=STR),
    'std_msgs/msg/String': _obj(data=STR),
    'foxglove.FrameTransforms': _obj(transforms=_arr(_obj(
        timestamp=FG_TIME, parent_frame_id=STR, child_frame_id=STR, translation=VEC3,
        rotation=QUAT))),
    'foxglove.SceneUpdate': _obj(deletions=_arr(_obj(timestamp=FG_TIME, type=INT, id=STR)),
                                 entities=_arr(ENTITY)),
}
#: topic -> schema name: what the server advertises
CHANNELS: dict[str, str] = {
    '/joint_states': 'sensor_msgs/msg/JointState',
    '/controller/reference': 'sensor_msgs/msg/JointState',     # position θd, velocity θ̇d
    '/tracking_error': 'sensor_msgs/msg/JointState',           # position θd - θ, velocity
    '/torque': 'sensor_msgs/msg/JointState',                   # effort τ (the command)
    '/plant/soil_force': 'geometry_msgs/msg/Vector3Stamped',   # x F, y Ft, z Fn
    '/diagnostics': 'diagnostic_msgs/msg/DiagnosticArray',
    '/controller/supervisor': 'diagnostic_msgs/msg/DiagnosticStatus',   # RUN / HOLD: reason
    '/controller/lifecycle_state': 'lifecycle_msgs/msg/State',
    '/robot_description': 'std_msgs/msg/String',
    '/tf': 'foxglove.FrameTransforms',
    '/arm': 'foxglove.SceneUpdate',
}
LIFECYCLE_IDS = {'unconfigured': 1, 'inactive': 2, 'active': 3, 'finalized': 4}
#: scene updates per second (the trace and the plan are resent whole each time)
SCENE_HZ = 10.0


def ros_time(t_ns: int) -> dict[str, int]:
    sec, nsec = divmod(int(t_ns), 1_000_000_000)
    return {'sec': sec, 'nanosec': nsec}


def fg_time(t_ns: int) -> dict[str, int]:
    sec, nsec = divmod(int(t_ns), 1_000_000_000)
    return {'sec': sec, 'nsec': nsec}


def _num(v: float) -> float | None:
    """JSON has no NaN: a value that is not finite is sent as null."""
    return float(v) if math.isfinite(v) else None


def joint_state(t_ns: int, names: Sequence[str], position: Sequence[float] = (),
                velocity: Sequence[float] = (), effort: Sequence[float] = ()) -> dict[str, Any]:
    return {'header': {'stamp': ros_time(t_ns), 'frame_id': ''}, 'name': list(names),
            'position': [_num(x) for x in position], 'velocity': [_num(x) for x in velocity],
            'effort': [_num(x) for x in effort]}


def _entity(t_ns: int, eid: str, **prims: Any) -> dict[str, Any]:
    e: dict[str, Any] = {'timestamp': fg_time(t_ns), 'frame_id': FIXED_FRAME, 'id': eid,
                         'lifetime': {'sec': 0, 'nsec': 0}, 'frame_locked': False,
                         'metadata': []}
    for k in ('arrows', 'cubes', 'spheres', 'cylinders', 'lines', 'triangles', 'texts',
              'models'):
        e[k] = prims.get(k, [])
    return e


_IDENTITY = {'position': {'x': 0.0, 'y': 0.0, 'z': 0.0},
             'orientation': {'x': 0.0, 'y': 0.0, 'z': 0.0, 'w': 1.0}}


def _line(points: Sequence[tuple[float, float]], rgba: tuple[float, ...],
          thickness: float) -> dict[str, Any]:
    r, g, b, a = rgba
    return {'type': 0, 'pose': _IDENTITY, 'thickness': thickness, 'scale_invariant': False,
            'points': [{'x': x, 'y': 0.0, 'z': z} for x, z in points],
            'color': {'r': r, 'g': g, 'b': b, 'a': a}, 'colors': [], 'indices': []}


def plan_scene(t_ns: int, plan: Sequence[tuple[float, float]]) -> dict[str, Any]:
    """The planned line, an entity of its own: sent when the plan changes (and to a client
    that subscribes), not with every update of the arm."""
    return {'deletions': [], 'entities': [
        _entity(t_ns, 'planned_line', lines=[_line(plan, (0.1, 0.4, 0.9, 1.0), 0.03)])]}


class TraceText:
    """The tip's trace (:class:`liveview.Trace`) as the JSON text of its points, each point
    encoded once: the trace is most of a scene update (up to 2000 points, 10 a second)."""

    def __init__(self, trace: Trace) -> None:
        self.trace = trace
        self.items: deque[str] = deque(maxlen=trace.points.maxlen)
        self.added, self.clears = trace.added, trace.clears

    def text(self, last: tuple[float, float]) -> str:
        """The points, ending at ``last`` (the current tip), as a JSON array."""
        tr = self.trace
        new = min(tr.added - self.added, len(tr.points))
        if tr.clears != self.clears:
            self.items.clear()
            new = len(tr.points)
        for x, z in islice(tr.points, len(tr.points) - new, None):
            self.items.append(json.dumps({'x': x, 'y': 0.0, 'z': z}))
        self.added, self.clears = tr.added, tr.clears
        tail = [] if tr.points and tr.points[-1] == last else [
            json.dumps({'x': last[0], 'y': 0.0, 'z': last[1]})]
        return '[' + ','.join([*self.items, *tail]) + ']'


def scene_update(t_ns: int, arm: Sequence[tuple[float, float]], trace: str,
                 soil: Sequence[float] | None, soil_scale: float = 1e-5) -> str:
    """The arm's links, the tip's trace (:meth:`TraceText.text`) and the soil force (an
    arrow at the tip, ``soil_scale`` m per N; x F, z Fn of plant/soil_force) in the x-z
    plane, as JSON text."""
    ents = [_entity(t_ns, 'links', lines=[_line(arm, (0.95, 0.75, 0.1, 1.0), 0.08)]),
            _entity(t_ns, 'tip_trace', lines=[_line((), (0.85, 0.1, 0.1, 1.0), 0.04)])]
    ents[1]['lines'][0]['points'] = _TRACE
    arrows = []
    if soil is not None and arm and all(math.isfinite(v) for v in soil):
        fx, fz = soil[0], soil[2]
        length = soil_scale * math.hypot(fx, fz)
        if length > 1e-6:
            ang = math.atan2(fz, fx)        # +x turned towards +z: about -y
            x, z = arm[-1]
            arrows.append({'pose': {'position': {'x': x, 'y': 0.0, 'z': z}, 'orientation': {
                'x': 0.0, 'y': -math.sin(0.5 * ang), 'z': 0.0, 'w': math.cos(0.5 * ang)}},
                'shaft_length': 0.8 * length, 'shaft_diameter': 0.05,
                'head_length': 0.2 * length, 'head_diameter': 0.12,
                'color': {'r': 0.2, 'g': 0.7, 'b': 0.2, 'a': 1.0}})
    ents.append(_entity(t_ns, 'soil_force', arrows=arrows))
    return json.dumps({'deletions': [], 'entities': ents}).replace(json.dumps(_TRACE), trace, 1)


_TRACE = '\x00trace'        # where the trace's text goes (no other string holds a NUL)


def frame_transforms(t_ns: int, transforms: Sequence[Any]) -> dict[str, Any]:
    return {'transforms': [
        {'timestamp': fg_time(t_ns), 'parent_frame_id': parent, 'child_frame_id': child,
         'translation': dict(zip('xyz', tr)), 'rotation': dict(zip('xyzw', rot))}
        for parent, child, tr, rot in transforms]}


def urdf_text() -> str:
    """urdf/excavator_arm.urdf of the source tree or of an install ('' if there is none)."""
    import sys
    here = Path(__file__).resolve()
    for cand in (here.parents[2] / 'urdf', here.parents[6] / 'share' / 'excavator_control' /
                 'urdf' if len(here.parents) > 6 else None,
                 Path(sys.prefix) / 'share' / 'excavator_control' / 'urdf'):
        if cand is not None and (cand / 'excavator_arm.urdf').is_file():
            return (cand / 'excavator_arm.urdf').read_text()
    return ''


class FoxgloveOut:
    """The Foxglove WebSocket server and its channels (:data:`CHANNELS`)."""

    def __init__(self, host: str, port: int, name: str = 'excavator live') -> None:
        import foxglove
        from foxglove.websocket import Capability, ServerListener
        self._resend = threading.Event()
        out = self

        class Listener(ServerListener):
            def on_subscribe(self, client: Any, channel: Any) -> None:
                out._resend.set()           # latched channels again, from the publisher

        self.server = foxglove.start_server(name=name, host=host, port=port,
                                            capabilities=[Capability.Time],
                                            server_listener=Listener())
        self.port = self.server.port
        self.channels = {
            topic: foxglove.Channel(topic, message_encoding='json', schema=foxglove.Schema(
                name=schema, encoding='jsonschema',
                data=json.dumps(SCHEMAS[schema]).encode()))
            for topic, schema in CHANNELS.items()}
        self.latched: dict[str, tuple[dict[str, Any], int]] = {}

    def wanted(self, topic: str) -> bool:
        """True if some client is subscribed to ``topic`` (else building it is skipped)."""
        return self.channels[topic].has_sinks()

    def log(self, topic: str, msg: dict[str, Any], t_ns: int, latch: bool = False) -> None:
        if latch:
            self.latched[topic] = (msg, t_ns)
        ch = self.channels[topic]
        if ch.has_sinks():
            ch.log(msg, log_time=int(t_ns))

    def time(self, t_ns: int) -> None:
        """The server's time (to clients, if any subscribes: a call costs ~1 ms)."""
        if any(ch.has_sinks() for ch in self.channels.values()):
            self.server.broadcast_time(int(t_ns))

    def resend_latched(self, force: bool = False) -> None:
        """The latched messages again, when a client has subscribed since (or ``force``)."""
        if force or self._resend.is_set():
            self._resend.clear()
            for topic, (msg, t_ns) in list(self.latched.items()):
                self.log(topic, msg, t_ns)

    def close(self) -> None:
        self.server.stop()
