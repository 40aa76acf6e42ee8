"""gimc_ros.ros.cdr against rclpy.serialization: the hand-packed bytes are the standard types.

rclpy/Fast CDR does not initialise padding bytes, and serialize_message returns a buffer longer
than the message for some types (JointState 68 for 60, Bool 8 for 5): the comparison masks
padding and checks that the bytes beyond our length are not part of the message (deserialize of
our shorter buffer gives the same message)."""
import math
import os
import time

import pytest
from rclpy.serialization import deserialize_message, serialize_message  # noqa: E402
from sensor_msgs.msg import JointState, Range  # noqa: E402
from std_msgs.msg import Bool, Float64  # noqa: E402

from gimc_ros.ros import cdr

STAMPS = [(0, 0), (1, 999_999_999), (1_765_000_000, 123_456_789), (-5, 7), (2**31 - 1, 1)]
VALUES = [0.0, 0.005, -1.25, 1e-300, 3.4e38, float("inf"), -0.0, 12345.678901234567]


def f32(x):
    import struct
    return struct.unpack("<f", struct.pack("<f", x))[0]


def masked_equal(ours: bytes, theirs: bytes, pad: set) -> bool:
    assert len(theirs) >= len(ours)
    return all(ours[i] == theirs[i] for i in range(len(ours)) if i not in pad)


# ------------------------------------------------------------------------------ Range
def ros_range(sec, ns, r, frame="gap_sensor", rad=1, fov=0.1, lo=0.0, hi=0.02, var=0.0):
    m = Range()
    m.header.stamp.sec, m.header.stamp.nanosec = sec, ns
    m.header.frame_id = frame
    m.radiation_type, m.field_of_view, m.min_range, m.max_range = rad, fov, lo, hi
    m.range, m.variance = r, var
    return m


@pytest.mark.parametrize("sec,ns", STAMPS)
@pytest.mark.parametrize("r", [v for v in VALUES if abs(v) < 3.5e38 or math.isinf(v)])
def test_range_bytes(sec, ns, r):
    p = cdr.RangePacker("gap_sensor", radiation_type=1, field_of_view=0.1, min_range=0.0,
                        max_range=0.02, variance=4e-12)
    ours = bytes(p.pack(sec, ns, r))
    theirs = serialize_message(ros_range(sec, ns, r, var=4e-12))
    assert len(ours) == 48 and p.off_range == 40 and p.off_variance == 44
    assert ours == theirs  # 'gap_sensor' leaves no padding at all: exact
    back = deserialize_message(ours, Range)
    assert (back.header.stamp.sec, back.header.stamp.nanosec) == (sec, ns)
    assert back.header.frame_id == "gap_sensor" and back.radiation_type == 1
    assert back.range == f32(r) or (math.isnan(r) and math.isnan(back.range))
    assert back.variance == f32(4e-12) and back.max_range == f32(0.02)
    assert cdr.unpack_range(theirs) == (sec, ns, f32(r))


@pytest.mark.parametrize("frame", ["", "a", "ab", "abc", "abcd", "gap_sensor", "sensor/gap_long_name"])
def test_range_other_frame_ids(frame):
    p = cdr.RangePacker(frame, radiation_type=0, field_of_view=0.5, min_range=0.001, max_range=0.03,
                        variance=1.5)
    ours = bytes(p.pack(3, 4, 0.0123))
    theirs = serialize_message(ros_range(3, 4, 0.0123, frame=frame, rad=0, fov=0.5, lo=0.001, hi=0.03,
                                         var=1.5))
    n = len(frame) + 1
    pad = set(range(16 + n + 1, p.off_fov))
    assert len(theirs) == len(ours)
    assert masked_equal(ours, theirs, pad)
    f = cdr.unpack_range_full(theirs)
    assert (f.sec, f.nanosec, f.frame_id, f.radiation_type) == (3, 4, frame, 0)
    assert (f.field_of_view, f.min_range, f.max_range, f.range, f.variance) == \
        (f32(0.5), f32(0.001), f32(0.03), f32(0.0123), 1.5)
    assert cdr.unpack_range(theirs) == (3, 4, f32(0.0123))
    assert deserialize_message(ours, Range).header.frame_id == frame


def test_range_pack_reuses_buffer():
    p = cdr.RangePacker()
    assert p.pack(1, 2, 0.1) is p.pack(3, 4, 0.2) is p.buf


# ------------------------------------------------------------------------------ JointState
JS_PAD = {17, 18, 19, 33, 34, 35, 48, 49, 50, 51}


def ros_js(sec, ns, e):
    m = JointState()
    m.header.stamp.sec, m.header.stamp.nanosec = sec, ns
    m.name = ["coil"]
    m.effort = [e]
    return m


@pytest.mark.parametrize("sec,ns", STAMPS)
@pytest.mark.parametrize("e", VALUES)
def test_joint_state_bytes(sec, ns, e):
    p = cdr.JointStatePacker()
    ours = bytes(p.pack(sec, ns, e))
    theirs = serialize_message(ros_js(sec, ns, e))
    assert len(ours) == cdr.JS_SIZE == 60 and p.off_effort == cdr.JS_OFF_EFFORT == 52
    assert masked_equal(ours, theirs, JS_PAD)
    back = deserialize_message(ours, JointState)
    assert (back.header.stamp.sec, back.header.stamp.nanosec) == (sec, ns)
    assert back.header.frame_id == "" and list(back.name) == ["coil"]
    assert len(back.position) == 0 and len(back.velocity) == 0
    assert list(back.effort) == [e] or (math.isnan(e) and math.isnan(back.effort[0]))
    if not math.isnan(e):  # the loop's reader, fast path, on rclpy's bytes and on ours
        assert cdr.unpack_command(theirs[:cdr.JS_SIZE]) == cdr.unpack_command(ours) == (sec, ns, e)
    assert cdr.unpack_joint_state(theirs) == (sec, ns, "", ["coil"], [], [], [e])


def test_joint_state_general_parser():
    m = JointState()
    m.header.stamp.sec, m.header.frame_id = 9, "base"
    m.name, m.position, m.velocity, m.effort = ["a", "coil2"], [1.0, 2.0], [], [3.0, 4.0]
    b = serialize_message(m)
    assert cdr.unpack_command(b) == (9, 0, 3.0)  # not the fast layout: the general parser
    assert cdr.unpack_joint_state(b) == (9, 0, "base", ["a", "coil2"], [1.0, 2.0], [], [3.0, 4.0])


# ------------------------------------------------------------------------------ Float64 / Bool
@pytest.mark.parametrize("x", VALUES + [float("nan")])
def test_float64(x):
    ours = bytes(cdr.Float64Packer().pack(x))
    theirs = serialize_message(Float64(data=x))
    assert ours == theirs  # no padding: exact, 12 bytes
    y = cdr.unpack_float64(theirs)
    assert y == x or (math.isnan(x) and math.isnan(y))
    z = deserialize_message(ours, Float64).data
    assert z == x or (math.isnan(x) and math.isnan(z))


@pytest.mark.parametrize("v", [True, False])
def test_bool(v):
    p = cdr.BoolPacker()
    ours = bytes(p.pack(v))
    theirs = serialize_message(Bool(data=v))
    assert len(ours) == 5 and ours == theirs[:5]  # serialize_message returns 8 bytes (3 trailing)
    assert (p.TRUE if v else p.FALSE) == ours
    assert cdr.unpack_bool(theirs) is v
    assert deserialize_message(ours, Bool).data is v


# ------------------------------------------------------------------------------ over real DDS
def test_raw_over_dds_both_ways():
    """Our bytes published raw reach a typed subscriber; a typed publisher's message reaches a
    raw subscriber as `bytes`, which our unpackers read. Also: publish() refuses a bytearray."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import qos_profile_sensor_data as Q

    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    os.environ.setdefault("ROS_DOMAIN_ID", "169")
    rclpy.init()
    try:
        node = rclpy.create_node("cdr_test")
        ex = SingleThreadedExecutor()
        ex.add_node(node)
        got_typed, got_raw = [], []
        pub_raw = node.create_publisher(JointState, "t_js_a", Q)
        node.create_subscription(JointState, "t_js_a", got_typed.append, Q)
        pub_typed = node.create_publisher(Range, "t_rg_b", Q)
        node.create_subscription(Range, "t_rg_b", got_raw.append, Q, raw=True)
        with pytest.raises(TypeError):
            pub_raw.publish(cdr.JointStatePacker().pack(1, 2, 3.0))  # bytearray refused
        t_end = time.monotonic() + 10
        while (not got_typed or not got_raw) and time.monotonic() < t_end:
            pub_raw.publish(bytes(cdr.JointStatePacker().pack(1, 2, 3.5)))
            pub_typed.publish(ros_range(5, 6, 0.004))
            ex.spin_once(timeout_sec=0.05)
        assert got_typed and got_raw
        m = got_typed[0]
        assert (m.header.stamp.sec, m.header.stamp.nanosec, list(m.name), list(m.effort)) == (1, 2, ["coil"], [3.5])
        b = got_raw[0]
        assert type(b) is bytes and len(b) == 48
        assert cdr.unpack_range(b) == (5, 6, f32(0.004))
        node.destroy_node()
    finally:
        rclpy.shutdown()


@pytest.mark.parametrize("sec,ns", STAMPS[:3])
def test_state_packer_round_trips(sec, ns):
    b = bytes(cdr.StatePacker("ball").pack(sec, ns, 0.005, -0.25, 0.53))
    m = deserialize_message(b, JointState)
    assert (m.header.stamp.sec, m.header.stamp.nanosec) == (sec, ns)
    assert list(m.name) == ["ball"] and m.header.frame_id == ""
    assert (list(m.position), list(m.velocity), list(m.effort)) == ([0.005], [-0.25], [0.53])


def test_unpack_command_fast_path_and_general_layouts():
    fast = bytes(cdr.JointStatePacker("coil").pack(3, 4, 0.75))
    assert cdr.unpack_command(fast) == (3, 4, 0.75)
    m = JointState(name=["a", "b"], position=[1.0], effort=[0.25, 0.5])
    m.header.stamp.sec = 9
    assert cdr.unpack_command(serialize_message(m)) == (9, 0, 0.25)
    assert math.isnan(cdr.unpack_command(serialize_message(JointState(name=["coil"])))[2])
