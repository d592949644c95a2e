"""The robot of a run, read from ``model.json`` (schema ``cosim-model-1``), with the model
identity and part digests of docs/protocol.md (sections 3.1 and 4.2) computed here from the
numbers, never copied from the plant, and the kinematics a model-based law needs.

Pure Python (no numpy needed): the arms have at most 16 joints.
"""

import json
import math
import struct
from dataclasses import dataclass
from typing import List, Optional, Sequence, Tuple

IDENTITY_MAGIC = b"cosim-model-1\0"

Vec3 = Tuple[float, float, float]
Mat3 = Tuple[Vec3, Vec3, Vec3]


def fnv1a64(data: bytes) -> int:
    """64-bit FNV-1a (offset basis 0xcbf29ce484222325, prime 0x100000001b3)."""
    h = 0xCBF29CE484222325
    for b in data:
        h = ((h ^ b) * 0x100000001B3) & 0xFFFFFFFFFFFFFFFF
    return h


@dataclass(frozen=True)
class Joint:
    """One joint, the body it moves and its actuator, as model.json gives them."""

    name: str
    kind: str  # "revolute" or "prismatic"
    rotation: Mat3  # placement in the parent body, rows
    translation: Vec3
    axis: Vec3
    position_limit: Optional[Tuple[float, float]]
    velocity_limit: Optional[float]
    mass: float
    com: Vec3
    inertia: Mat3
    torque_limit: Optional[Tuple[float, float]]


def _v(x) -> Vec3:
    return (float(x[0]), float(x[1]), float(x[2]))


def _m(x) -> Mat3:
    return (_v(x[0]), _v(x[1]), _v(x[2]))


class ModelError(ValueError):
    """model.json is not a model this package understands; the message says what is wrong."""


class Model:
    """A robot model: ``dof``, ``task_dim``, ``task``, ``dt_ns``, ``gravity``, ``joints``,
    ``tip_rotation``, ``tip_translation``; ``identity`` and ``part_digests`` as the
    handshake compares them."""

    def __init__(self, d: dict, source: str = "model.json"):
        if not isinstance(d, dict):
            raise ModelError(f"{source}: not a cosim-model-1 description (not a JSON object)")
        try:
            if d.get("schema") != "cosim-model-1":
                raise ModelError(f"schema {d.get('schema')!r}, expected 'cosim-model-1'")
            self.name = d.get("name", "")
            self.task = d["task"]
            if self.task not in ("planar", "position", "pose"):
                raise ModelError(f"task {self.task!r}: one of 'planar', 'position', 'pose'")
            self.task_dim = int(d["task_dim"])
            self.dt_ns = d.get("dt_ns")
            self.gravity = _v(d["gravity"])
            self.tip_rotation = _m(d["tip"]["rotation"])
            self.tip_translation = _v(d["tip"]["translation"])
            self.joints: List[Joint] = []
            for i, j in enumerate(d["joints"]):
                if not isinstance(j, dict):
                    raise ModelError(f"joints[{i}] is not an object")
                if j["kind"] not in ("revolute", "prismatic"):
                    raise ModelError(f"joints[{i}].kind {j['kind']!r}")
                pl, tl = j.get("position_limit"), j.get("torque_limit")
                vl = j.get("velocity_limit")
                self.joints.append(
                    Joint(
                        name=j.get("name", ""),
                        kind=j["kind"],
                        rotation=_m(j["placement"]["rotation"]),
                        translation=_v(j["placement"]["translation"]),
                        axis=_v(j["axis"]),
                        position_limit=None if pl is None else (float(pl[0]), float(pl[1])),
                        velocity_limit=None if vl is None else float(vl),
                        mass=float(j["mass"]),
                        com=_v(j["com"]),
                        inertia=_m(j["inertia"]),
                        torque_limit=None if tl is None else (float(tl[0]), float(tl[1])),
                    )
                )
        except ModelError as e:
            raise ModelError(f"{source}: {e}") from None
        except (KeyError, TypeError, IndexError, ValueError, AttributeError) as e:
            raise ModelError(f"{source}: not a cosim-model-1 description ({e!r})") from None
        self.dof = len(self.joints)
        if d.get("dof") not in (None, self.dof):
            raise ModelError(f"{source}: dof {d['dof']} but {self.dof} joints")
        if self.dt_ns is not None and not (isinstance(self.dt_ns, int) and self.dt_ns > 0):
            raise ModelError(f"{source}: dt_ns {self.dt_ns!r} must be a positive integer")
        self._derive()
        stated = d.get("identity")
        if stated is not None and stated != f"{self.identity:#018x}":
            raise ModelError(
                f"{source}: the identity computed from its numbers, {self.identity:#018x}, is "
                f"not the {stated} it states (a description edited by hand, or of another "
                f"schema version)"
            )

    def _derive(self) -> None:
        self._parts = self._identity_parts()
        self.identity = fnv1a64(IDENTITY_MAGIC + struct.pack("<I", self.dof) + b"".join(
            b for _, b in self._parts))
        self.part_digests = [fnv1a64(b) & 0xFFFFFFFF for _, b in self._parts]
        self.part_names = [n for n, _ in self._parts]

    @classmethod
    def from_file(cls, path: str) -> "Model":
        try:
            with open(path, encoding="utf-8") as f:
                text = f.read()
        except (OSError, UnicodeDecodeError) as e:
            raise ModelError(f"{path}: cannot be read ({e})") from None
        return cls.from_json(text, source=str(path))

    @classmethod
    def from_json(cls, text: str, source: str = "model.json") -> "Model":
        try:
            d = json.loads(text)
        except json.JSONDecodeError as e:
            raise ModelError(f"{source}: not JSON ({e})") from None
        return cls(d, source=source)

    def without_torque_limits(self) -> "Model":
        """The same robot with every actuator torque limit removed (``--no-torque-limits``)."""
        import copy
        import dataclasses

        m = copy.copy(self)
        m.joints = [dataclasses.replace(j, torque_limit=None) for j in self.joints]
        m._derive()
        return m

    # -- identity (docs/protocol.md, sections 3.1 and 4.2) --------------------------------

    def _identity_parts(self) -> List[Tuple[str, bytes]]:
        def f(*xs: float) -> bytes:
            return struct.pack(f"<{len(xs)}d", *xs)

        def mat(m: Mat3) -> bytes:
            return f(*m[0], *m[1], *m[2])

        def opt(v, n: int) -> bytes:
            return b"\x01" + f(*v) if v is not None else b"\x00" + bytes(8 * n)

        parts = []
        for i, j in enumerate(self.joints, start=1):
            kind = b"\x00" if j.kind == "revolute" else b"\x01"
            parts.append((f"joint {i} kind, placement or axis",
                          kind + mat(j.rotation) + f(*j.translation) + f(*j.axis)))
            vl = None if j.velocity_limit is None else (j.velocity_limit,)
            parts.append((f"joint {i} position or velocity limit",
                          opt(j.position_limit, 2) + opt(vl, 1)))
            parts.append((f"body {i} mass, centre of mass or inertia",
                          f(j.mass) + f(*j.com) + mat(j.inertia)))
            parts.append((f"joint {i} torque limit", opt(j.torque_limit, 2)))
        parts.append(("tip frame", mat(self.tip_rotation) + f(*self.tip_translation)))
        parts.append(("gravity", f(*self.gravity)))
        task = {"planar": 0, "position": 1, "pose": 2}.get(self.task)
        if task is None:
            raise ModelError(f"task {self.task!r}")
        parts.append(("task space", bytes([task])))
        return parts

    def differing_parts(self, peer_digests: Sequence[int]) -> Optional[List[str]]:
        """The names of the parts in which a model with ``peer_digests`` differs from this one;
        ``None`` when the peer sent none or another number of them."""
        if not peer_digests or len(peer_digests) != len(self.part_digests):
            return None
        return [n for n, a, b in zip(self.part_names, self.part_digests, peer_digests) if a != b]

    # -- kinematics ------------------------------------------------------------------------

    def frames(self, q: Sequence[float]):
        """Per joint, in the world frame: its body's rotation R_i, its origin o_i, its axis z_i
        and its body's centre of mass c_i; and the tip position. The joint frame is the
        parent's frame composed with the placement, then turned (revolute) or shifted
        (prismatic) by q_i about / along the axis."""
        if len(q) != self.dof:
            raise ValueError(f"q has {len(q)} entries, the model {self.dof} joints")
        rot: Mat3 = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
        o: Vec3 = (0.0, 0.0, 0.0)
        out = []
        for j, qi in zip(self.joints, q):
            rj = _mm(rot, j.rotation)
            oj = _add(o, _mv(rot, j.translation))
            z = _mv(rj, j.axis)
            if j.kind == "revolute":
                rot, o = _mm(rj, _axis_rotation(j.axis, qi)), oj
            else:
                rot, o = rj, _add(oj, _scale(z, qi))
            out.append((rot, o, z, _add(o, _mv(rot, j.com))))
        tip = _add(o, _mv(rot, self.tip_translation))
        return out, tip

    def gravity_torque(self, q: Sequence[float]) -> List[float]:
        """g(q): the joint torques that hold the arm still against gravity,
        g_i = -sum_{j>=i} m_j gravity . dc_j/dq_i, with dc_j/dq_i = z_i x (c_j - o_i) for a
        revolute joint and z_i for a prismatic one."""
        fr, _ = self.frames(q)
        g = []
        for i, (_, oi, zi, _) in enumerate(fr):
            s = 0.0
            for j in range(i, self.dof):
                cj = fr[j][3]
                d = _cross(zi, _sub(cj, oi)) if self.joints[i].kind == "revolute" else zi
                s += self.joints[j].mass * _dot(self.gravity, d)
            g.append(-s)
        return g

    def mass_matrix_diagonal(self, q: Sequence[float]) -> List[float]:
        """M_ii(q) = sum_{j>=i} m_j |dc_j/dq_i|^2 + w_i^T I_j w_i, with w_i = z_i for a revolute
        joint and 0 for a prismatic one, I_j the body's inertia in the world frame."""
        fr, _ = self.frames(q)
        out = []
        for i, (_, oi, zi, _) in enumerate(fr):
            revolute = self.joints[i].kind == "revolute"
            s = 0.0
            for j in range(i, self.dof):
                rj, _, _, cj = fr[j]
                d = _cross(zi, _sub(cj, oi)) if revolute else zi
                s += self.joints[j].mass * _dot(d, d)
                if revolute:
                    w = _mtv(rj, zi)  # the axis in body j's frame
                    s += _dot(w, _mv(self.joints[j].inertia, w))
            out.append(s)
        return out

    def tip_position(self, q: Sequence[float]) -> Vec3:
        return self.frames(q)[1]


def _dot(a, b) -> float:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _add(a, b) -> Vec3:
    return (a[0] + b[0], a[1] + b[1], a[2] + b[2])


def _sub(a, b) -> Vec3:
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


def _scale(a, s) -> Vec3:
    return (a[0] * s, a[1] * s, a[2] * s)


def _cross(a, b) -> Vec3:
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _mv(m, v) -> Vec3:
    return (_dot(m[0], v), _dot(m[1], v), _dot(m[2], v))


def _mtv(m, v) -> Vec3:
    return (
        m[0][0] * v[0] + m[1][0] * v[1] + m[2][0] * v[2],
        m[0][1] * v[0] + m[1][1] * v[1] + m[2][1] * v[2],
        m[0][2] * v[0] + m[1][2] * v[1] + m[2][2] * v[2],
    )


def _mm(a, b) -> Mat3:
    cols = [(b[0][k], b[1][k], b[2][k]) for k in range(3)]
    return tuple(tuple(_dot(a[r], cols[k]) for k in range(3)) for r in range(3))  # type: ignore


def _axis_rotation(axis, q) -> Mat3:
    """Rodrigues: the rotation by q about the unit ``axis``."""
    x, y, z = axis
    c, s = math.cos(q), math.sin(q)
    t = 1.0 - c
    return (
        (c + x * x * t, x * y * t - z * s, x * z * t + y * s),
        (y * x * t + z * s, c + y * y * t, y * z * t - x * s),
        (z * x * t - y * s, z * y * t + x * s, c + z * z * t),
    )
