"""The wire structures of docs/protocol.md (section 3) as ctypes, and the packing rules of the
handshake (sections 4.1, 4.2 and 6).

The iceoryx2 Python package accepts a ``ctypes.Structure`` as payload when its static
``type_name()`` returns the Rust type name and its size and alignment match; these do.
"""

import ctypes
import hashlib
import struct

MAX_DOF = 16
MAX_TASK = 6
PROTOCOL_VERSION = 4

HELLO, STEP, END, ABORT = 1, 2, 3, 4
KIND_NAMES = {HELLO: "Hello", STEP: "Step", END: "End", ABORT: "Abort"}

FLAG_TASK_NOT_HELD = 1
FLAG_ALLOCATION_REPORTED = 2


class Header(ctypes.Structure):
    """Fields every message starts with (56 bytes)."""

    _fields_ = [
        ("protocol", ctypes.c_uint32),
        ("kind", ctypes.c_uint32),
        ("step", ctypes.c_uint64),
        ("dof", ctypes.c_uint32),
        ("task_dim", ctypes.c_uint32),
        ("dt_ns", ctypes.c_uint64),
        ("model_hash", ctypes.c_uint64),
        ("run_token", ctypes.c_uint64),
        ("controller_token", ctypes.c_uint64),
    ]

    @staticmethod
    def type_name() -> str:
        return "CosimHeaderV3"


class PlantState(ctypes.Structure):
    """What the plant publishes (440 bytes)."""

    _fields_ = [
        ("header", Header),
        ("q", ctypes.c_double * MAX_DOF),
        ("qd", ctypes.c_double * MAX_DOF),
        ("tau_applied", ctypes.c_double * MAX_DOF),
    ]

    @staticmethod
    def type_name() -> str:
        return "CosimPlantStateV3"


class JointCommand(ctypes.Structure):
    """What the controller publishes (568 bytes)."""

    _fields_ = [
        ("header", Header),
        ("saturated", ctypes.c_uint32),
        ("flags", ctypes.c_uint32),
        ("tau", ctypes.c_double * MAX_DOF),
        ("tau_raw", ctypes.c_double * MAX_DOF),
        ("p_d", ctypes.c_double * MAX_TASK),
        ("v_d", ctypes.c_double * MAX_TASK),
        ("vnull_d", ctypes.c_double * MAX_DOF),
        ("task_residual", ctypes.c_double),
        ("task_scale", ctypes.c_double),
        ("iterations", ctypes.c_uint32),
        ("compute_ns", ctypes.c_uint32),
    ]

    @staticmethod
    def type_name() -> str:
        return "CosimJointCommandV4"


assert ctypes.sizeof(Header) == 56
assert ctypes.sizeof(PlantState) == 440
assert ctypes.sizeof(JointCommand) == 568
assert ctypes.alignment(JointCommand) == 8


def tag(c: int) -> int:
    """What the plant puts in ``controller_token`` for the controller whose token is ``c``."""
    return int.from_bytes(hashlib.sha1(c.to_bytes(8, "little")).digest()[:8], "little")


def _slots_bytes(arrays) -> bytes:
    return b"".join(bytes(a) for a in arrays)


def _fill_slots(arrays, data: bytes) -> None:
    """Writes ``data`` (zero-padded) into the f64 slots of ``arrays``, in order, as raw bytes."""
    offset = 0
    for a in arrays:
        size = ctypes.sizeof(a)
        chunk = data[offset : offset + size].ljust(size, b"\0")
        ctypes.memmove(ctypes.addressof(a), chunk, size)
        offset += size


def pack_text(text: str, arrays) -> None:
    """UTF-8, NUL-padded, cut at a character boundary so that one NUL remains (section 6)."""
    cap = sum(ctypes.sizeof(a) for a in arrays) - 1
    raw = text.encode("utf-8")
    if len(raw) > cap:
        raw = raw[:cap].decode("utf-8", errors="ignore").encode("utf-8")
    _fill_slots(arrays, raw)


def unpack_text(arrays):
    """The text ``pack_text`` wrote, or ``None`` when there is none."""
    raw = _slots_bytes(arrays).split(b"\0", 1)[0]
    return raw.decode("utf-8", errors="replace") if raw else None


def pack_digests(digests, arrays) -> None:
    """The part-digest block of section 4.2: a u32 count, then the u32 digests."""
    words = [len(digests)] + list(digests)
    _fill_slots(arrays, struct.pack(f"<{len(words)}I", *words))


def unpack_digests(arrays):
    """The digests of a block; an empty list when the peer sent none (or garbage)."""
    raw = _slots_bytes(arrays)
    words = struct.unpack(f"<{len(raw) // 4}I", raw)
    count = words[0]
    if count == 0 or count >= len(words):
        return []
    return list(words[1 : 1 + count])


def state_digests(s: PlantState):
    return unpack_digests([s.q, s.qd, s.tau_applied])


def abort_reason(s: PlantState):
    return unpack_text([s.q, s.qd])


def command_hello(header: Header, digests, name: str) -> JointCommand:
    c = JointCommand()
    c.header = header
    c.header.kind = HELLO
    pack_digests(digests, [c.tau, c.tau_raw, c.vnull_d])
    pack_text(name, [c.p_d, c.v_d])
    return c


def command_abort(header: Header, step: int, reason: str) -> JointCommand:
    c = JointCommand()
    c.header = header
    c.header.kind = ABORT
    c.header.step = step
    pack_text(reason, [c.tau, c.tau_raw])
    return c
