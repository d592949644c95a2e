"""The controller's end of a run over iceoryx2 (docs/protocol.md, sections 1, 2 and 7): the
four services with the settings both sides must request, one node named
``cosim/<run>/controller``, and waiting in bounded slices that notice a dead plant and a stop
request.
"""

import ctypes
import os
import re
import time

import iceoryx2 as iox2

from .wire import JointCommand, PlantState

RUN_ID = re.compile(r"^[A-Za-z0-9_-]{1,64}$")

#: Longest single blocking wait; after an empty slice the plant's node is looked up.
SLICE_S = 0.05
#: A remaining wait shorter than this is polled: iceoryx2 turns a timeout below the socket
#: timeout's resolution into "wait forever" (docs/protocol.md, section 7).
MIN_BLOCK_S = 100e-6
#: How long ``hybrid`` polls before it blocks.
HYBRID_SPIN_S = 50e-6

WAITS = ("spin", "hybrid", "block")


class LinkError(RuntimeError):
    """The link failed: the message names the run, the peer and what happened."""


class Timeout(LinkError):
    pass


class PeerGone(LinkError):
    pass


class Interrupted(LinkError):
    pass


def _log_level():
    """iceoryx2's log level: ``Error``, or ``COSIM_IOX2_LOG`` (docs/protocol.md, section 1)."""
    name = os.environ.get("COSIM_IOX2_LOG", "error").strip().capitalize()
    return getattr(iox2.LogLevel, name, iox2.LogLevel.Error)


class ControllerLink:
    """Receives ``PlantState`` and publishes ``JointCommand`` for run ``run_id``.

    ``stop`` is a callable returning True once a stop was requested (checked every slice)."""

    def __init__(self, run_id: str, wait: str = "hybrid", stop=lambda: False):
        if not RUN_ID.match(run_id or ""):
            raise LinkError(
                f"run id {run_id!r}: 1 to 64 characters out of A-Z a-z 0-9 _ -"
            )
        if wait not in WAITS:
            raise LinkError(f"wait {wait!r}: one of {', '.join(WAITS)}")
        self.run = run_id
        self.wait = wait
        self.stop = stop
        iox2.set_log_level(_log_level())
        # iceoryx2's built-in defaults, as the Rust side uses them (never an iceoryx2.toml).
        self.config = iox2.config.default()
        self.plant_node = f"cosim/{run_id}/plant"
        self.plant_seen = False
        try:
            self.node = (
                iox2.NodeBuilder.new()
                .name(iox2.NodeName.new(f"cosim/{run_id}/controller"))
                .config(self.config)
                .signal_handling_mode(iox2.SignalHandlingMode.Disabled)
                .create(iox2.ServiceType.Ipc)
            )
            state = self._pubsub("state", PlantState)
            command = self._pubsub("command", JointCommand)
            self.sub = state.subscriber_builder().create()
            self.pub = command.publisher_builder().create()
            self.listener = self._event("state/event").listener_builder().create()
            self.notifier = self._event("command/event").notifier_builder().create()
        except Exception as e:  # iceoryx2 raises its own exception types
            raise LinkError(f"run {run_id}: opening the controller's link failed: {e!r}") from None

    def _pubsub(self, what, payload):
        return (
            self.node.service_builder(iox2.ServiceName.new(f"cosim/{self.run}/{what}"))
            .publish_subscribe(payload)
            .history_size(0)
            .subscriber_max_buffer_size(8)
            .enable_safe_overflow(True)
            .max_publishers(1)
            .max_subscribers(4)
            .max_nodes(8)
            .open_or_create()
        )

    def _event(self, what):
        return (
            self.node.service_builder(iox2.ServiceName.new(f"cosim/{self.run}/{what}"))
            .event()
            .max_notifiers(4)
            .max_listeners(4)
            .max_nodes(8)
            .open_or_create()
        )

    def check_plant_now(self) -> None:
        """Looks the plant's node up at once (call it when a message of the plant arrived:
        the plant is certainly listed then, so that its leaving later is noticed)."""
        self._check_plant()

    def send(self, cmd: JointCommand) -> None:
        """Publishes ``cmd`` and notifies the plant."""
        try:
            self.pub.send_copy(cmd)
            self.notifier.notify()
        except Exception as e:
            raise LinkError(f"run {self.run}: send on cosim/{self.run}/command failed: {e!r}") from None

    def try_recv(self):
        """The next state, or None."""
        try:
            sample = self.sub.receive()
        except Exception as e:
            raise LinkError(f"run {self.run}: receive on cosim/{self.run}/state failed: {e!r}") from None
        if sample is None:
            return None
        s = PlantState()
        ctypes.memmove(ctypes.addressof(s), sample.payload_ptr, ctypes.sizeof(PlantState))
        sample.delete()
        return s

    def recv(self, deadline: float) -> PlantState:
        """The next state, waiting until ``deadline`` (``time.monotonic()``): polling
        (``spin``), polling briefly and then blocking (``hybrid``), or blocking (``block``),
        never longer than one slice without checking the stop request and the plant."""
        started = time.monotonic()
        spin_until = {"spin": float("inf"), "hybrid": started + HYBRID_SPIN_S}.get(self.wait, 0.0)
        checked = started
        while True:
            s = self.try_recv()
            if s is not None:
                return s
            if self.stop():
                raise Interrupted(f"run {self.run}: stopped by a signal while waiting for the plant")
            now = time.monotonic()
            if now >= deadline:
                raise Timeout(
                    f"run {self.run}: no message from the plant ({self.plant_node}) within "
                    f"{now - started:.1f} s"
                )
            if now < spin_until or deadline - now < MIN_BLOCK_S:
                if now - checked >= SLICE_S:
                    self._check_plant_or_last_message()
                    checked = now
                continue
            try:
                self.listener.timed_wait(
                    iox2.Duration.from_secs_f64(min(SLICE_S, deadline - now))
                )
            except iox2.ListenerWaitError as e:
                # A signal cut the wait short (InterruptSignal): look at the stop request.
                if "InterruptSignal" not in repr(e):
                    raise LinkError(f"run {self.run}: waiting on cosim/{self.run}/state/event failed: {e!r}") from None
            # Liveness by elapsed time, so that frequent wake-ups cannot starve it.
            if time.monotonic() - checked >= SLICE_S and not self.sub.has_samples():
                self._check_plant_or_last_message()
                checked = time.monotonic()

    def _check_plant_or_last_message(self) -> None:
        try:
            self._check_plant()
        except PeerGone:
            if not self.sub.has_samples():
                raise

    def _check_plant(self) -> None:
        """Fails with PeerGone when the plant's node is dead, or gone after it was seen (a
        message it sent just before is still delivered first, by ``recv``'s next look)."""
        try:
            nodes = iox2.Node.list(iox2.ServiceType.Ipc, self.config)
        except Exception:
            return
        for n in nodes:
            view = n._0
            details = getattr(view, "details", None)
            if details is None or details.name.as_str() != self.plant_node:
                continue
            if isinstance(n, iox2.NodeState.Dead):
                raise PeerGone(f"run {self.run}: the plant ({self.plant_node}) is gone (it died)")
            self.plant_seen = True
            return
        if self.plant_seen:
            raise PeerGone(f"run {self.run}: the plant ({self.plant_node}) is gone (it left)")

    def close(self) -> None:
        """Releases the ports; the node goes with the last reference."""
        for port in ("notifier", "listener", "pub", "sub"):
            p = getattr(self, port, None)
            if p is not None:
                p.delete()
                setattr(self, port, None)
        self.node = None
