"""The loop's messages as rosbags objects: the type stores, builders of the messages (bag
writing, the encoders' templates) and rosbags' serialisation of any type. No rclpy.
"""
from __future__ import annotations

from typing import Any, Sequence

import numpy as np
from rosbags.typesys.store import Typestore

from . import bag_types
from .cdr import CdrError
from ..core import interfaces as itf

#: the loop's types (:mod:`.bag_types`: rosbags' ROS 2 Jazzy definitions of them)
STORE = Typestore(bag_types)
T = STORE.types
_FULL: list[Typestore] = []


def full_store() -> Typestore:
    """rosbags' whole ROS 2 Jazzy type store (0.1 s to import), loaded at its first use."""
    if not _FULL:
        from rosbags.typesys import Stores, get_typestore
        _FULL.append(get_typestore(Stores.ROS2_JAZZY))
    return _FULL[0]


def store_for(msgtype: str) -> Typestore:
    """:data:`STORE` if it holds ``msgtype``, else the whole Jazzy store."""
    return STORE if msgtype in STORE.fielddefs else full_store()


_EMPTY = np.zeros(0)


def header(t_ns: int, frame_id: str = '') -> Any:
    return T['std_msgs/msg/Header'](stamp=_time(t_ns), frame_id=frame_id)


def _arr(v: Sequence[float] | None) -> np.ndarray:
    return _EMPTY if v is None else np.asarray(v, dtype=np.float64)


def joint_state(t_ns: int, names: Sequence[str], position: Sequence[float] | None = None,
                velocity: Sequence[float] | None = None,
                effort: Sequence[float] | None = None) -> Any:
    return T['sensor_msgs/msg/JointState'](header=header(t_ns), name=list(names),
                                           position=_arr(position), velocity=_arr(velocity),
                                           effort=_arr(effort))


def float64_array(values: Sequence[float], label: str | None = None) -> Any:
    """Float64MultiArray; with ``label`` one dimension (size = stride = len(values))."""
    n = len(values)
    dims = [] if label is None else [T['std_msgs/msg/MultiArrayDimension'](
        label=label, size=n, stride=n)]
    return T['std_msgs/msg/Float64MultiArray'](
        layout=T['std_msgs/msg/MultiArrayLayout'](dim=dims, data_offset=0), data=_arr(values))


def vector3_stamped(t_ns: int, x: float, y: float, z: float) -> Any:
    return T['geometry_msgs/msg/Vector3Stamped'](
        header=header(t_ns), vector=T['geometry_msgs/msg/Vector3'](x=x, y=y, z=z))


def _time(t_ns: int) -> Any:
    sec, nsec = itf.split_ns(t_ns)
    return T['builtin_interfaces/msg/Time'](sec=sec, nanosec=nsec)


def clock(t_ns: int) -> Any:
    return T['rosgraph_msgs/msg/Clock'](clock=_time(t_ns))


def string(text: str) -> Any:
    return T['std_msgs/msg/String'](data=text)


def joint_trajectory(traj: Any) -> Any:
    """A :class:`~excavator_control.core.trajectory.JointTrajectoryData` as a message."""
    points = []
    for i, t in enumerate(traj.times_ns):
        sec, nsec = itf.split_ns(int(t))
        points.append(T['trajectory_msgs/msg/JointTrajectoryPoint'](
            positions=traj.positions[i].copy(), velocities=traj.velocities[i].copy(),
            accelerations=traj.accelerations[i].copy(), effort=_EMPTY,
            time_from_start=T['builtin_interfaces/msg/Duration'](sec=sec, nanosec=nsec)))
    return T['trajectory_msgs/msg/JointTrajectory'](
        header=header(traj.start_ns), joint_names=list(traj.joint_names), points=points)


def serialize(msg: Any, msgtype: str) -> bytes:
    """rosbags' CDR (little endian) of a rosbags message."""
    return bytes(store_for(msgtype).serialize_cdr(msg, msgtype))


def deserialize(data: bytes, msgtype: str) -> Any:
    """rosbags' message of a CDR, tolerant of trailing bytes (Fast CDR buffers can end with
    some: 8 zero bytes seen after a JointState with an empty sequence<double>; rosbags
    refuses more than 3); CdrError."""
    store = store_for(msgtype)
    try:
        return store.deserialize_cdr(data, msgtype)
    except Exception as exc:  # noqa: BLE001 - SerdeError and friends
        if 'size mismatch' in str(exc) and len(data) > 4 and data[:2] in (b'\0\0', b'\0\1'):
            try:
                md = store.get_msgdef(msgtype)
                func = md.deserialize_cdr_le if data[1] else md.deserialize_cdr_be
                return func(data[4:], 0, md.cls, store)[0]
            except Exception:  # noqa: BLE001
                pass
        raise CdrError(f'cannot decode a {msgtype} message: {exc}') from None
