"""Hand-rolled CDR (XCDR1, little endian, the encoding rmw_fastrtps_cpp uses) for the four message
types of the 1 kHz loop, without importing ROS.

Every packer owns ONE preallocated ``bytearray`` whose constant parts (encapsulation header,
frame_id, name ['coil'], sequence lengths, Range limits) are written once at construction; a
``pack(...)`` call only ``struct.pack_into``s the changing fields at fixed offsets (stamp, value)
and returns the same bytearray (no allocation). ``rclpy`` ``Publisher.publish`` only accepts
``bytes`` (an ``isinstance(msg, bytes)`` check), so a publisher needs ``bytes(buf)`` (one small
allocation) -- or call the pybind publisher directly, whose ``publish_raw`` also takes a
bytearray (see report.md; measured there).

Layout notes (offsets are absolute, i.e. include the 4-byte encapsulation header 00 01 00 00;
CDR alignment is relative to the byte after it, which is 4-aligned, so only 8-byte fields need
the ``-4`` correction):

* Range, frame_id 'gap_sensor' (11 bytes with the NUL): sec@4 i32, nanosec@8 u32, len@12,
  'gap_sensor\\0'@16..26, radiation_type@27 u8, field_of_view@28, min_range@32, max_range@36,
  range@40, variance@44 (f32, Jazzy) -> 48 bytes.
* JointState, frame_id '', name ['coil'], position [], velocity [], effort [e]: sec@4, nanosec@8,
  frame_id len=1 @12, '\\0'@16, (pad 3), name len=1 @20, 'coil' len=5 @24, 'coil\\0'@28..32,
  (pad 3), position len=0 @36, velocity len=0 @40, effort len=1 @44, (pad 4: the f64 is 8-aligned
  relative to byte 4), effort[0]@52 f64 -> 60 bytes.
* Float64: data@4 f64 (relative offset 0) -> 12 bytes.  Bool: data@4 u8 -> 5 bytes.

Padding bytes are zero here; rclpy/Fast CDR leaves them (and, for JointState, 8 bytes after the
end of the message that serialize_message returns: 68 bytes for a 60-byte message) uninitialised,
so a byte-for-byte comparison with serialize_message must mask them (tests_cdr.py does).
"""
from __future__ import annotations

import struct

ENCAP_LE = b"\x00\x01\x00\x00"  # CDR_LE, options 0

_I32U32 = struct.Struct("<iI")
_F32 = struct.Struct("<f")
_F64 = struct.Struct("<d")
_U32 = struct.Struct("<I")
_B = struct.Struct("<B")


def _align(off: int, n: int) -> int:
    """Align absolute offset ``off`` to ``n`` relative to the CDR origin at byte 4."""
    rel = off - 4
    return 4 + (rel + n - 1) // n * n


def _string_bytes(s: str) -> bytes:
    b = s.encode("utf-8") + b"\x00"
    return _U32.pack(len(b)) + b


# --------------------------------------------------------------------------------------------
# sensor_msgs/msg/Range
# --------------------------------------------------------------------------------------------
class RangePacker:
    """Preallocated serialized sensor_msgs/msg/Range with a fixed frame_id; ``pack`` writes the
    stamp and the range into the buffer and returns it (same object every call)."""

    def __init__(self, frame_id: str = "gap_sensor", radiation_type: int = 1,
                 field_of_view: float = 0.0, min_range: float = 0.0, max_range: float = 0.0,
                 variance: float = 0.0):
        fid = _string_bytes(frame_id)
        off = 12 + len(fid)  # radiation_type (u8, no alignment)
        self.off_radiation = off
        self.off_fov = _align(off + 1, 4)
        self.off_min = self.off_fov + 4
        self.off_max = self.off_fov + 8
        self.off_range = self.off_fov + 12
        self.off_variance = self.off_fov + 16
        self.size = self.off_fov + 20
        b = bytearray(self.size)
        b[0:4] = ENCAP_LE
        b[12:12 + len(fid)] = fid
        b[off] = radiation_type
        struct.pack_into("<ffff", b, self.off_fov, field_of_view, min_range, max_range, 0.0)
        _F32.pack_into(b, self.off_variance, variance)
        self.buf = b
        # stamp@4 and range are one pack_into each; bind them once
        self._ps = _I32U32.pack_into
        self._pr = _F32.pack_into

    def pack(self, sec: int, nanosec: int, range_m: float) -> bytearray:
        b = self.buf
        self._ps(b, 4, sec, nanosec)
        self._pr(b, self.off_range, range_m)
        return b

class RangeFields:
    """All fields of a Range, from :func:`unpack_range_full`."""

    __slots__ = ("sec", "nanosec", "frame_id", "radiation_type", "field_of_view", "min_range",
                 "max_range", "range", "variance")


def unpack_range(b, _u=_I32U32.unpack_from, _f=_F32.unpack_from, _l=_U32.unpack_from):
    """(sec, nanosec, range) from any serialized Range (any frame_id): reads the frame_id length
    to find the floats. ``b``: bytes / bytearray / memoryview."""
    sec, ns = _u(b, 4)
    n = _l(b, 12)[0]  # frame_id length incl. NUL; string at 16, radiation_type at 16 + n
    off_fov = (16 + n + 1 + 3) & ~3  # f32 4-aligned (absolute == relative: origin 4 is 4-aligned)
    return sec, ns, _f(b, off_fov + 12)[0]


def unpack_range_full(b) -> RangeFields:
    r = RangeFields()
    r.sec, r.nanosec = _I32U32.unpack_from(b, 4)
    n = _U32.unpack_from(b, 12)[0]
    r.frame_id = bytes(b[16:16 + n - 1]).decode("utf-8")
    r.radiation_type = b[16 + n]
    off = _align(16 + n + 1, 4)
    (r.field_of_view, r.min_range, r.max_range, r.range, r.variance) = struct.unpack_from("<fffff", b, off)
    return r


# --------------------------------------------------------------------------------------------
# sensor_msgs/msg/JointState: name ['coil'], effort [current], position = velocity = []
# --------------------------------------------------------------------------------------------
JS_OFF_EFFORT = 52
JS_SIZE = 60


def _joint_state_template(name: str = "coil") -> tuple[bytearray, int]:
    b = bytearray(4)
    b[0:4] = ENCAP_LE
    b += b"\x00" * 8  # stamp
    b += _string_bytes("")  # frame_id ''
    while (len(b) - 4) % 4:
        b.append(0)
    b += _U32.pack(1) + _string_bytes(name)  # name [name]
    while (len(b) - 4) % 4:
        b.append(0)
    b += _U32.pack(0) + _U32.pack(0) + _U32.pack(1)  # position [], velocity [], effort len 1
    while (len(b) - 4) % 8:
        b.append(0)
    off = len(b)
    b += b"\x00" * 8
    return b, off


class JointStatePacker:
    """Preallocated serialized JointState(name=[name], effort=[e]); ``pack`` writes stamp and
    effort and returns the buffer (same object every call)."""

    def __init__(self, name: str = "coil"):
        self.buf, self.off_effort = _joint_state_template(name)
        self.size = len(self.buf)
        self._ps = _I32U32.pack_into
        self._pe = _F64.pack_into

    def pack(self, sec: int, nanosec: int, effort: float) -> bytearray:
        b = self.buf
        self._ps(b, 4, sec, nanosec)
        self._pe(b, self.off_effort, effort)
        return b


def unpack_command(b, _u=_I32U32.unpack_from, _f=_F64.unpack_from):
    """Once per sample: (sec, nanosec, effort[0]) of a serialised JointState command; the fast
    path for the controller's layout (60 bytes, no position / velocity, one effort: checked on
    the sequence lengths by integer indexing, nothing allocated), the general parser otherwise.
    effort[0] is NaN when the message has no effort."""
    if len(b) == JS_SIZE and b[36] == 0 and b[40] == 0 and b[44] == 1:
        sec, ns = _u(b, 4)
        return sec, ns, _f(b, JS_OFF_EFFORT)[0]
    sec, ns, _, _, _, _, effort = unpack_joint_state(b)
    return sec, ns, (effort[0] if effort else float("nan"))


def unpack_joint_state(b) -> tuple[int, int, str, list, list, list, list]:
    """General parser: (sec, nanosec, frame_id, name, position, velocity, effort)."""
    sec, ns = _I32U32.unpack_from(b, 4)
    off = 12

    def string(off):
        n = _U32.unpack_from(b, off)[0]
        s = bytes(b[off + 4:off + 4 + n - 1]).decode("utf-8", "replace")  # as plantio.c: bytes are skipped
        return s, _align(off + 4 + n, 4)

    frame_id, off = string(off)
    n = _U32.unpack_from(b, off)[0]
    off += 4
    names = []
    for _ in range(n):
        s, off = string(off)
        names.append(s)
    seqs = []
    for _ in range(3):
        off = _align(off, 4)
        n = _U32.unpack_from(b, off)[0]
        off += 4
        if n:
            off = _align(off, 8)
        seqs.append(list(struct.unpack_from(f"<{n}d", b, off)))
        off += 8 * n
    return (sec, ns, frame_id, names, *seqs)


# --------------------------------------------------------------------------------------------
# std_msgs/msg/Float64, std_msgs/msg/Bool
# --------------------------------------------------------------------------------------------
class Float64Packer:
    def __init__(self):
        self.buf = bytearray(ENCAP_LE + b"\x00" * 8)
        self._p = _F64.pack_into

    def pack(self, x: float) -> bytearray:
        self._p(self.buf, 4, x)
        return self.buf


def unpack_float64(b, _f=_F64.unpack_from) -> float:
    return _f(b, 4)[0]


class BoolPacker:
    def __init__(self):
        self.buf = bytearray(ENCAP_LE + b"\x00")
        self.TRUE = ENCAP_LE + b"\x01"  # immutable bytes: publish(bool) needs no copy at all
        self.FALSE = ENCAP_LE + b"\x00"

    def pack(self, v: bool) -> bytearray:
        self.buf[4] = 1 if v else 0
        return self.buf


def unpack_bool(b) -> bool:
    return b[4] != 0


class StatePacker:
    """Preallocated serialised JointState(name=[name], position=[x], velocity=[v], effort=[e]),
    frame_id '' (the plant's ``true_state``); ``pack`` writes stamp and the three values."""

    def __init__(self, name: str = "ball"):
        b = bytearray(ENCAP_LE) + b"\x00" * 8 + _string_bytes("")
        while (len(b) - 4) % 4:
            b.append(0)
        b += _U32.pack(1) + _string_bytes(name)
        offs = []
        for _ in range(3):
            while (len(b) - 4) % 4:
                b.append(0)
            b += _U32.pack(1)
            while (len(b) - 4) % 8:
                b.append(0)
            offs.append(len(b))
            b += b"\x00" * 8
        self.buf = b
        self.size = len(b)
        self.offsets = tuple(offs)  #: byte offsets of position[0], velocity[0], effort[0]
        self._ps = _I32U32.pack_into
        self._pf = _F64.pack_into

    def pack(self, sec: int, nanosec: int, position: float, velocity: float, effort: float) -> bytearray:
        b, (op, ov, oe) = self.buf, self.offsets
        self._ps(b, 4, sec, nanosec)
        self._pf(b, op, position)
        self._pf(b, ov, velocity)
        self._pf(b, oe, effort)
        return b
