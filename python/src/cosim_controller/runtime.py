"""The controller side of a run (docs/protocol.md, sections 4 to 6): handshake with tokens and
model check, then one command per state until the plant ends the run.
"""

import math
import secrets
import time
from dataclasses import dataclass, field
from typing import Callable, List, Optional, Sequence, Union

from . import wire
from .link import ControllerLink, Interrupted, LinkError, Timeout
from .model import Model

#: Longest wait for the plant's answer to an Abort (so that it can still read ours).
LINGER_S = 2.0


@dataclass
class State:
    """The state of step k as the plant sent it (first ``dof`` entries)."""

    step: int
    t: float
    q: List[float]
    qd: List[float]
    tau_applied: List[float]


@dataclass
class Command:
    """What a law returns when it has more to say than the torque. Only ``tau`` drives the
    plant; the rest is recorded in its log (``tau_raw`` defaults to ``tau``)."""

    tau: Sequence[float]
    tau_raw: Optional[Sequence[float]] = None
    p_d: Sequence[float] = field(default_factory=list)
    v_d: Sequence[float] = field(default_factory=list)
    vnull_d: Sequence[float] = field(default_factory=list)
    saturated: int = 0
    task_not_held: bool = False
    task_residual: float = 0.0
    #: Share s of the task acceleration a torque allocation kept, within [0, 1].
    task_scale: float = 1.0
    #: Iterations of the law's torque allocation at this step.
    iterations: int = 0


#: A law: ``compute(step, t, q, qd)`` returns the torque (one float per joint) or a Command.
Law = Callable[[int, float, List[float], List[float]], Union[Sequence[float], Command]]


class ControllerError(RuntimeError):
    """The run failed on the controller's side; the message says why and at which step."""


def step_time(step: int, dt_ns: int) -> float:
    """t_k as the built-in controllers compute it: ``k * (dt_ns * 1e-9)`` (protocol.md §5)."""
    return step * (dt_ns * 1e-9)


def new_token() -> int:
    while True:
        t = secrets.randbits(64)
        if t:
            return t


class Runtime:
    """Turns states into commands for ``law`` on ``model``; knows the tokens and the Hello."""

    def __init__(self, model: Model, law: Law, name: str, dt_ns: int):
        if model.dof > wire.MAX_DOF or model.task_dim > wire.MAX_TASK:
            raise ControllerError(f"model has {model.dof} joints / task {model.task_dim}: too large")
        self.model, self.law, self.name, self.dt_ns = model, law, name, dt_ns
        self.token = new_token()
        self.tag = wire.tag(self.token)
        self.header = wire.Header(
            protocol=wire.PROTOCOL_VERSION,
            kind=wire.HELLO,
            step=0,
            dof=model.dof,
            task_dim=model.task_dim,
            dt_ns=dt_ns,
            model_hash=model.identity,
            run_token=0,
            controller_token=self.token,
        )
        self.answered = 0
        self.foreign = 0

    def hello(self) -> wire.JointCommand:
        return wire.command_hello(self.header, self.model.part_digests, self.name)

    def check(self, plant: wire.PlantState) -> Optional[str]:
        """The handshake mismatch with the plant's Hello, as text; None when they agree."""
        h = plant.header
        for field_name, own, peer in (
            ("protocol version", self.header.protocol, h.protocol),
            ("dof", self.header.dof, h.dof),
            ("task dimension", self.header.task_dim, h.task_dim),
            ("dt_ns", self.header.dt_ns, h.dt_ns),
        ):
            if own != peer:
                return f"handshake mismatch on {field_name}: this controller has {own}, the plant has {peer}"
        if h.model_hash != self.header.model_hash:
            text = (
                f"handshake mismatch on model hash: this controller has {self.header.model_hash:#018x}, "
                f"the plant has {h.model_hash:#018x}"
            )
            parts = self.model.differing_parts(wire.state_digests(plant))
            if parts:
                text += "; the models differ in " + ", ".join(parts)
            elif parts is None:
                text += "; the plant sent no part digests to tell where"
            return text
        return None

    def respond(self, s: wire.PlantState) -> wire.JointCommand:
        k, n = s.header.step, self.model.dof
        if s.header.dof != n:
            raise ControllerError(f"step {k}: state with dof {s.header.dof} but the model has {n}")
        q, qd = list(s.q[:n]), list(s.qd[:n])
        for i in range(n):
            if not (math.isfinite(q[i]) and math.isfinite(qd[i])):
                raise ControllerError(f"step {k}: non-finite joint {i + 1} state q = {q[i]}, qd = {qd[i]}")
        started = time.perf_counter_ns()
        out = self.law(k, step_time(k, self.dt_ns), q, qd)
        compute_ns = time.perf_counter_ns() - started
        if not isinstance(out, Command):
            out = Command(tau=out)
        tau = [float(x) for x in out.tau]
        if len(tau) != n:
            raise ControllerError(f"step {k}: the law returned {len(tau)} torques for {n} joints")
        bad = [i for i, x in enumerate(tau) if not math.isfinite(x)]
        if bad:
            raise ControllerError(f"step {k}: non-finite torque {tau[bad[0]]} on joint {bad[0] + 1}")
        c = wire.JointCommand()
        c.header = self.header
        c.header.kind = wire.STEP
        c.header.step = k
        raw = tau if out.tau_raw is None else [float(x) for x in out.tau_raw]
        for i in range(n):
            c.tau[i] = tau[i]
            c.tau_raw[i] = raw[i]
        m = self.model.task_dim
        r = max(n - m, 0)
        for name, dst, src, want in (("p_d", c.p_d, out.p_d, m), ("v_d", c.v_d, out.v_d, m),
                                     ("vnull_d", c.vnull_d, out.vnull_d, r)):
            values = [float(x) for x in src]
            # Empty: not reported. Anything else must be one value per coordinate: a longer
            # list would be cut without a word, a shorter one padded with zeros.
            if values and len(values) != want:
                raise ControllerError(
                    f"step {k}: Command.{name} has {len(values)} values; the task has {want} "
                    f"(task dimension {m}, {n} joints), or give none")
            for i, x in enumerate(values):
                dst[i] = x
        c.saturated = int(out.saturated)
        c.flags = wire.FLAG_ALLOCATION_REPORTED | (wire.FLAG_TASK_NOT_HELD if out.task_not_held else 0)
        c.task_residual = float(out.task_residual)
        s = float(out.task_scale)
        if not 0.0 <= s <= 1.0:
            raise ControllerError(f"step {k}: task scale {s} outside [0, 1]")
        c.task_scale = s
        iterations = int(out.iterations)
        if not 0 <= iterations < 2**32:
            raise ControllerError(f"step {k}: {iterations} iterations do not fit the message")
        c.iterations = iterations
        c.compute_ns = min(compute_ns, 2**32 - 1)
        self.answered += 1
        return c

    def origin(self, h: wire.Header) -> str:
        """``"own"``: the bound plant, addressing this controller (a Hello of the bound plant
        invites any controller); ``"foreign"``: another run token; ``"other"``: the run's plant,
        bound to another controller."""
        if h.run_token != self.header.run_token:
            return "foreign"
        if h.kind == wire.HELLO or h.controller_token == self.tag:
            return "own"
        return "other"

    def message(self, kind: int, step: int) -> wire.JointCommand:
        c = wire.JointCommand()
        c.header = self.header
        c.header.kind = kind
        c.header.step = step
        return c


# How long the controller waits for the plant before it says so (as the Rust processes do).
WAIT_NOTICE_AFTER_S = 1.0


def _recv_noting(link: ControllerLink, deadline: float, notice) -> wire.PlantState:
    """``link.recv(deadline)``, calling ``notice()`` once if nothing came within
    WAIT_NOTICE_AFTER_S; a Timeout then names the whole wait."""
    started = time.monotonic()
    first = min(deadline, started + WAIT_NOTICE_AFTER_S)
    try:
        return link.recv(first)
    except Timeout:
        if first >= deadline:
            raise
    if notice is not None:
        notice()
    try:
        return link.recv(deadline)
    except Timeout as e:
        raise Timeout(
            f"run {link.run}: no message from the plant ({link.plant_node}) within "
            f"{time.monotonic() - started:.1f} s"
        ) from e


def run(
    runtime: Runtime,
    link: ControllerLink,
    connect_timeout: float,
    step_timeout: float,
    notice=None,
) -> int:
    """Runs the controller side until the plant sends End; returns the steps answered.

    ``notice``, if given, is called once when the plant has not appeared within a second.
    Raises ControllerError (or LinkError) with the reason; before it does, it tells the plant
    with an Abort whenever the plant can still act on it."""
    deadline = time.monotonic() + connect_timeout
    while True:
        plant = _recv_noting(link, deadline, notice)
        notice = None
        if plant.header.kind == wire.HELLO:
            break
        if plant.header.kind == wire.ABORT:
            raise ControllerError(
                "the plant aborted the run before the handshake: "
                + (wire.abort_reason(plant) or "no reason given")
            )
    runtime.header.run_token = plant.header.run_token
    reply = runtime.hello()
    # The plant is certainly alive now (it waits for this reply): from here on its node
    # leaving is noticed.
    link.check_plant_now()
    link.send(reply)
    mismatch = runtime.check(plant)
    if mismatch:
        link.send(wire.command_abort(runtime.header, 0, f"controller: {mismatch}"))
        _linger(link, runtime.header.run_token)
        raise ControllerError(mismatch)
    while True:
        try:
            first = link.recv(time.monotonic() + step_timeout)
        except Interrupted:
            k = runtime.answered
            link.send(wire.command_abort(runtime.header, k, "controller: stopped by a signal (SIGINT or SIGTERM)"))
            raise
        # Everything that has arrived, in order: in real time states can queue up behind a
        # slow law, and only the newest Step is answered (in lockstep there is one at a time).
        batch = [first]
        more = link.try_recv()
        while more is not None:
            batch.append(more)
            more = link.try_recv()
        ours = [s for s in batch if runtime.origin(s.header) != "foreign"]
        runtime.foreign += len(batch) - len(ours)
        last_step = max((i for i, s in enumerate(ours) if s.header.kind == wire.STEP), default=None)
        for i, s in enumerate(ours):
            h = s.header
            if h.kind == wire.HELLO:
                # The plant re-sent its Hello before it saw the reply, or invites again in
                # real time: answer with the same reply.
                link.send(reply)
                continue
            if runtime.origin(h) == "other":
                raise ControllerError(
                    f"step {h.step}: the plant of this run is driven by another controller now"
                )
            if h.kind == wire.STEP:
                if i != last_step:
                    continue
                try:
                    cmd = runtime.respond(s)
                except Exception as e:
                    link.send(wire.command_abort(runtime.header, h.step, f"controller: {e}"))
                    raise ControllerError(str(e)) from e
                link.send(cmd)
            elif h.kind == wire.END:
                link.send(runtime.message(wire.END, h.step))
                return runtime.answered
            elif h.kind == wire.ABORT:
                raise ControllerError(
                    f"the plant aborted the run at step {h.step}: {wire.abort_reason(s) or 'no reason given'}"
                )
            else:
                raise ControllerError(f"step {h.step}: state of unknown kind {h.kind}")


def _linger(link: ControllerLink, run_token: int) -> None:
    """Waits up to LINGER_S for the plant's Abort (or for it to leave)."""
    deadline = time.monotonic() + LINGER_S
    try:
        while True:
            s = link.recv(deadline)
            if s.header.run_token == run_token and s.header.kind in (wire.ABORT, wire.END):
                return
    except LinkError:
        return
