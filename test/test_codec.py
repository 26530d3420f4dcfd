"""The messages' codec: the bytes its encoders give are rosbags' own serialisation, rclpy
reads them; its decoders read what rclpy and rosbags write; bad bytes are refused with a
reason."""
from __future__ import annotations

import random

import numpy as np
import pytest

from excavator_control.core import interfaces as itf
from excavator_control.core.params import JOINTS, load_preset
from excavator_control.messages import cdr, checker, codec, rosmsg

JS, F64, V3S = ('sensor_msgs/msg/JointState', 'std_msgs/msg/Float64MultiArray',
                'geometry_msgs/msg/Vector3Stamped')


def rclpy_types():
    from geometry_msgs.msg import Vector3Stamped
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray
    return JointState, Float64MultiArray, Vector3Stamped, Clock


@pytest.mark.parametrize('sizes', [(3, 3, 3), (3, 0, 3), (0, 0, 0), (2, 1, 0)])
def test_joint_state_encoder_is_rosbags_serialisation_and_rclpy_reads_it(sizes) -> None:
    from rclpy.serialization import deserialize_message
    JointState = rclpy_types()[0]
    enc = codec.encoder('joint_state', JOINTS, sizes)
    rnd = random.Random(1)
    for k in range(20):
        vals = [[rnd.uniform(-5, 5) for _ in range(n)] for n in sizes]
        t = 7_123_456_789 + k * 999_999_937
        data = enc.encode(t, *[v for v in vals if v])
        assert data == rosmsg.serialize(rosmsg.joint_state(t, JOINTS, *[v or None for v in vals]),
                                        JS)
        m = deserialize_message(data, JointState)
        assert m.header.stamp.sec * itf.NS_PER_S + m.header.stamp.nanosec == t
        assert list(m.name) == list(JOINTS)
        assert [list(m.position), list(m.velocity), list(m.effort)] == vals
        assert rosmsg.deserialize(data, JS).header.stamp.nanosec == t % itf.NS_PER_S


def test_other_encoders_are_rosbags_serialisation_and_rclpy_reads_them() -> None:
    from rclpy.serialization import deserialize_message
    _, Float64MultiArray, Vector3Stamped, Clock = rclpy_types()
    data = codec.encoder('float64_array').encode(None, (1.5, -2.0, 3e5))
    assert data == rosmsg.serialize(rosmsg.float64_array([1.5, -2.0, 3e5]), F64)
    assert list(deserialize_message(data, Float64MultiArray).data) == [1.5, -2.0, 3e5]
    t = 1_234_567_890_123_456_789
    data = codec.encoder('answer').encode(t, (1.5, -2.5, 3.5))
    assert data == rosmsg.serialize(rosmsg.float64_array([1.5, -2.5, 3.5], itf.answer_label(t)),
                                    F64)
    dim = deserialize_message(data, Float64MultiArray).layout.dim[0]
    assert (dim.label, dim.size, dim.stride) == (itf.answer_label(t), 3, 3)
    assert codec.answer_stamp(data) == t and not codec.is_hold_output(data)
    data = codec.encoder('hold').encode(None, (4.0, 5.0, 6.0))
    assert deserialize_message(data, Float64MultiArray).layout.dim[0].label == itf.HOLD_LABEL
    assert codec.is_hold_output(data) and codec.answer_stamp(data) is None
    data = codec.encoder('vector3_stamped').encode(1_000_000_001, (1.0, 2.0, 3.0))
    assert data == rosmsg.serialize(rosmsg.vector3_stamped(1_000_000_001, 1.0, 2.0, 3.0), V3S)
    m = deserialize_message(data, Vector3Stamped)
    assert (m.header.stamp.sec, m.header.stamp.nanosec, m.vector.z) == (1, 1, 3.0)
    m = deserialize_message(codec.encoder('clock').encode(5_000_000_006), Clock)
    assert (m.clock.sec, m.clock.nanosec) == (5, 6)
    with pytest.raises(ValueError, match="no encoder of 'pose'"):
        codec.encoder('pose')


def test_encode_many_is_encode_row_by_row() -> None:
    rng = np.random.default_rng(2)
    t = np.arange(50, dtype=np.int64) * 1_000_003 + 3
    q, qd = rng.normal(size=(50, 3)), rng.normal(size=(50, 3))
    one = codec.encoder('joint_state', JOINTS, (3, 0, 3))
    assert codec.encode_joint_states(t, JOINTS, q, None, qd) == [
        one.encode(int(ti), a, b) for ti, a, b in zip(t, q, qd)]
    assert codec.encode_answers(t, q) == [codec.encoder('answer').encode(int(ti), a)
                                          for ti, a in zip(t, q)]
    assert codec.encode_vector3_stamped(t, q) == [
        codec.encoder('vector3_stamped').encode(int(ti), a) for ti, a in zip(t, q)]


def test_decoders_read_what_rclpy_and_rosbags_write() -> None:
    from rclpy.serialization import serialize_message
    from std_msgs.msg import MultiArrayDimension
    JointState, Float64MultiArray, _, _ = rclpy_types()
    rnd = random.Random(3)
    dec = codec.JointStateDecoder()
    for _ in range(500):
        m = JointState()
        m.header.stamp.sec = rnd.randint(-2**31, 2**31 - 1)
        m.header.stamp.nanosec = rnd.randint(0, 999_999_999)
        m.header.frame_id = ''.join(rnd.choice('ab\u00e9') for _ in range(rnd.randint(0, 3)))
        m.name = [''.join(rnd.choice('xy_\u00fc') for _ in range(rnd.randint(0, 4)))
                  for _ in range(rnd.randint(0, 4))]
        m.position, m.velocity, m.effort = ([rnd.uniform(-1e3, 1e3) for _ in range(
            rnd.randint(0, 4))] for _ in range(3))
        data = serialize_message(m)
        want = (m.header.stamp.sec, m.header.stamp.nanosec, list(m.name), tuple(m.position),
                tuple(m.velocity), tuple(m.effort))
        assert dec.decode(data) == want
        assert dec.decode(data) == want          # the layout seen last: the fast path
        assert codec.decode_joint_state(data) == want
        f = Float64MultiArray()
        f.layout.dim = [MultiArrayDimension(label='d' * rnd.randint(0, 3), size=3, stride=3)
                        for _ in range(rnd.randint(0, 2))]
        f.data = [rnd.random() for _ in range(rnd.randint(0, 4))]
        assert codec.decode_float64_array(serialize_message(f)) == tuple(f.data)
        assert codec.decode_answer(serialize_message(f)) == (None, tuple(f.data))
    # big endian (rosbags writes it; rmw_fastrtps does not)
    msg = rosmsg.joint_state(3_000_000_004, JOINTS, [1.0, 2.0, 3.0], [4.0, 5.0, 6.0])
    data = bytes(rosmsg.STORE.serialize_cdr(msg, JS, little_endian=False))
    assert data[1] == 0
    assert codec.decode_joint_state(data) == (3, 4, list(JOINTS), (1.0, 2.0, 3.0),
                                              (4.0, 5.0, 6.0), ())


def test_answer_decoder_fast_path_gives_what_the_walk_gives() -> None:
    enc = codec.encoder('answer')
    for t in (0, 5, 10**18, 9_999_999_999_999_999_999):
        data = enc.encode(t, (1.0, float(t), -3.0))
        assert codec.decode_answer(data) == (t, (1.0, float(t), -3.0))
    bad = bytearray(enc.encode(7, (1.0, 2.0, 3.0)))
    bad[bad.index(b'answer ') + 10] = ord('x')          # not a digit: no answer
    assert codec.decode_answer(bytes(bad)) == (None, (1.0, 2.0, 3.0))
    assert codec.answer_stamp(bytes(bad)) is None
    hold = codec.encoder('hold').encode(None, (1.0, 2.0, 3.0))
    assert codec.decode_answer(hold) == codec.decode_answer(hold) == (None, (1.0, 2.0, 3.0))


def test_batch_decoders_give_what_one_by_one_gives() -> None:
    rng = np.random.default_rng(4)
    t = np.arange(30, dtype=np.int64) * 1_000_000 + 7
    q, qd = rng.normal(size=(30, 3)), rng.normal(size=(30, 3))
    raw = codec.encode_joint_states(t, JOINTS, q, qd, None)
    t_ns, arrays = codec.decode_joint_states(raw, JOINTS)
    assert np.array_equal(t_ns, t) and arrays[2] is None
    assert np.array_equal(arrays[0], q) and np.array_equal(arrays[1], qd)
    # another order of the joints, an extra one: one by one, by name
    order = (JOINTS[2], 'extra', JOINTS[0], JOINTS[1])
    other = codec.encode_joint_states(t[:1] + 1, order, q[:1, [2, 0, 0, 1]], None, None)
    t_ns, arrays = codec.decode_joint_states(raw + other, JOINTS)
    assert t_ns[-1] == t[0] + 1 and np.array_equal(arrays[0], np.vstack([q, q[:1]]))
    assert np.isnan(arrays[1][-1]).all() and np.array_equal(arrays[1][:-1], qd)
    with pytest.raises(ValueError, match=r"joint\(s\) \['stick_joint'\] missing"):
        codec.decode_joint_states(raw + codec.encode_joint_states(
            t[:1], (JOINTS[0], JOINTS[2], 'x'), q[:1], None, None), JOINTS)
    answers = codec.encode_answers(t, q)
    for cmds in (answers, answers[:5] + [codec.encoder('float64_array').encode(None, q[5])]):
        vals, stamps = codec.decode_answers(cmds, 3)
        assert np.array_equal(vals, q[:len(cmds)])
        assert stamps.tolist() == [codec.answer_stamp(d) or -1 for d in cmds]
    with pytest.raises(cdr.CdrError, match=r'message 1 has 2 values, expected 3'):
        codec.decode_answers([answers[0], codec.encoder('float64_array', sizes=(2,)).encode(
            None, (1.0, 2.0))], 3)
    st, xyz = codec.decode_vector3_stampeds(codec.encode_vector3_stamped(t, q))
    assert np.array_equal(st, t) and np.array_equal(xyz, q)


def test_trajectory_round_trips_through_rclpy_and_rosbags() -> None:
    from rclpy.serialization import deserialize_message, serialize_message
    from trajectory_msgs.msg import JointTrajectory
    from excavator_control.core.controller import build_plan
    traj = build_plan(load_preset('paper_smc')).trajectory
    data = codec.encode_trajectory(traj)
    m = deserialize_message(data, JointTrajectory)
    assert len(m.points) == len(traj.times_ns) == codec.trajectory_points(data)
    back = codec.decode_trajectory(serialize_message(m))
    assert back.joint_names == traj.joint_names and back.start_ns == traj.start_ns
    assert back.times_ns == tuple(int(t) for t in traj.times_ns)
    for f in ('positions', 'velocities', 'accelerations'):
        assert np.array_equal(getattr(back, f), getattr(traj, f)), f
    m.points[1].velocities = [0.0]
    with pytest.raises(ValueError, match='trajectory point 1: 1 velocities for 3 joints'):
        codec.decode_trajectory(serialize_message(m))
    with pytest.raises(cdr.CdrError, match='cannot decode'):
        codec.decode_trajectory(data[:40])


def test_malformed_bytes_are_refused_with_the_reason() -> None:
    good = codec.encoder('joint_state', JOINTS).encode(1, (1.0,) * 3, (2.0,) * 3, (3.0,) * 3)
    dec = codec.JointStateDecoder()
    with pytest.raises(cdr.CdrError, match='encapsulation'):
        dec.decode(b'\x07\x07' + good[2:])
    with pytest.raises(cdr.CdrError, match='encapsulation'):
        codec.decode_float64_array(b'\x07\x07')
    with pytest.raises(cdr.CdrError, match='3 x 8 bytes at byte 84: message ends at byte 90'):
        codec.decode_joint_state(good[:90])
    with pytest.raises(cdr.CdrError, match='string at byte 28: length 11 of 2 left'):
        codec.decode_joint_state(good[:30])
    bad = bytearray(good)
    bad[bad.index(b'stick')] = 0xff
    with pytest.raises(cdr.CdrError, match='not UTF-8'):
        dec.decode(bytes(bad))
    bad = bytearray(good)
    bad[bad.index(b'boom_joint') + 10] = 0x41
    with pytest.raises(cdr.CdrError, match='no NUL terminator'):
        codec.decode_joint_state(bytes(bad))
    bad = bytearray(good)
    bad[20:24] = (10**6).to_bytes(4, 'little')                 # the names count
    with pytest.raises(cdr.CdrError, match=r'name at byte 24: 1000000 elements'):
        codec.decode_joint_state(bytes(bad))
    with pytest.raises(cdr.CdrError, match='message ends'):
        codec.decode_vector3_stamped(codec.encoder('vector3_stamped').encode(1, (1, 2, 3))[:40])
    with pytest.raises(cdr.CdrError, match='cannot decode a std_msgs/msg/String'):
        rosmsg.deserialize(b'\x00\x01\x00\x00\xff\xff\xff\x00', 'std_msgs/msg/String')
    assert codec.answer_stamp(b'\x00\x01') is None and not codec.is_hold_output(b'')
    assert codec.header_stamp(good) == (0, 1) and codec.header_stamp(b'\x00\x01') is None


def test_checker_accepts_the_loops_messages_and_nothing_else() -> None:
    names = ['boom_joint', 'stick_joint', 'bucket_joint']
    rows = np.arange(15.0).reshape(5, 3)
    t = np.arange(5) * 10**6
    good = {
        itf.JOINT_STATES: codec.encode_joint_states(t, names, rows, rows, rows),
        itf.SOIL: codec.encode_vector3_stamped(t, rows),
        itf.COMMANDS: codec.encode_answers(t, rows) + [codec.encoder('hold').encode(
            None, (1.0, 2.0, 3.0))],
        itf.GAINS: codec.encode_joint_states(t, names, rows, None, rows),
        itf.CONTROLLER_CONFIG: [rosmsg.serialize(rosmsg.string('a: 1 ü'), 'std_msgs/msg/String')],
        itf.TRAJECTORY: [codec.encode_trajectory(__import__(
            'excavator_control.core.controller', fromlist=['build_plan']).build_plan(
                load_preset('paper_smc')).trajectory)],
    }
    rnd = random.Random(13)
    for topic, msgs in good.items():
        check = checker.Checker(itf.TOPIC_TYPES[topic])
        for data in msgs:
            check.check(data)
            check.check(data + bytes(8))              # Fast CDR's trailing bytes
        assert check.slow <= 4, topic                 # one layout (and the HOLD output)
        for data in msgs[:1]:
            for cut in range(0, len(data) - 12, max(1, len(data) // 300)):   # truncations
                with pytest.raises(cdr.CdrError):
                    check.check(data[:cut])
        for _ in range(300):                           # random bytes after a CDR header
            junk = b'\x00\x01\x00\x00' + bytes(rnd.getrandbits(8)
                                               for _ in range(rnd.randrange(0, 200)))
            with pytest.raises(cdr.CdrError):
                check.check(junk)
    check = checker.Checker(JS)
    with pytest.raises(cdr.CdrError, match='encapsulation'):
        check.check(b'\x07\x07\x00\x00' + good[itf.JOINT_STATES][0][4:])
    with pytest.raises(cdr.CdrError, match='20 bytes after the message'):
        check.check(good[itf.JOINT_STATES][0] + bytes(20))
    bad = bytearray(good[itf.JOINT_STATES][0])
    bad[bad.index(b'stick')] = 0xff                   # a joint name that is not UTF-8
    with pytest.raises(cdr.CdrError, match='UTF-8'):
        check.check(bytes(bad))
    label = bytearray(good[itf.COMMANDS][0])
    label[label.index(b'answer') + len(itf.answer_label(0))] = 0x41   # its NUL overwritten
    with pytest.raises(cdr.CdrError, match='NUL'):
        checker.Checker(F64).check(bytes(label))
    with pytest.raises(ValueError, match="no message type 'x_msgs/msg/Nothing'"):
        checker.Checker('x_msgs/msg/Nothing')
