//! What every transport's links share: how a side waits for the peer's next message under each
//! [`WaitStrategy`], and the handshake. A transport implements `Port` (send, a non-blocking
//! receive, a bounded blocking wait, the peer's liveness) and its links call the functions
//! here, so that the iceoryx2 and the Zenoh links wait, time out, notice a dead peer and
//! answer repeated `Hello`s the same way.

use std::time::{Duration, Instant};

use super::{Role, TransportError};
use crate::msg::{Header, JointCommand, MsgKind, PlantState};
use crate::wait::WaitStrategy;

/// Upper bound of one blocking wait; the peer's liveness is checked whenever one expires idle.
pub const MAX_WAIT_SLICE: Duration = Duration::from_millis(50);

/// Shortest blocking wait handed to a transport. A shorter remainder is polled instead:
/// iceoryx2 turns a timeout below the resolution of the socket timeout (1 µs) into
/// `SO_RCVTIMEO {0, 0}`, which means wait forever, and a wake-up costs tens of µs anyway.
pub const MIN_BLOCKING_WAIT: Duration = Duration::from_micros(100);

/// Attempts between two `yield_now` calls (and deadline/liveness checks) of
/// [`WaitStrategy::Spin`].
pub const SPIN_YIELD_EVERY: u32 = 256;

/// Attempts between two `yield_now` calls in the spinning phase of [`WaitStrategy::Hybrid`].
pub const HYBRID_YIELD_EVERY: u32 = 256;

/// Attempts between two looks at the deadline in the spinning phase of
/// [`WaitStrategy::Hybrid`].
pub const HYBRID_CLOCK_EVERY: u32 = 32;

/// Tuning of a link's waiting behaviour, the same for every transport.
///
/// `Spin` busy-polls the receiver, yielding the CPU every [`SPIN_YIELD_EVERY`] attempts so
/// that a peer sharing the core still runs, and checks the peer's liveness every `wait_slice`;
/// `Hybrid` polls [`Tuning::spin_tries`] times, then blocks in slices; `Block` blocks at once
/// (`Hybrid` with `spin_tries = 0`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Tuning {
    /// How a receiver waits (default [`WaitStrategy::Hybrid`]).
    pub wait: WaitStrategy,
    /// With [`WaitStrategy::Hybrid`]: non-blocking receive attempts (with `spin_loop`, and
    /// `yield_now` every [`HYBRID_YIELD_EVERY`] attempts, a look at the deadline every
    /// [`HYBRID_CLOCK_EVERY`]) before the receiver blocks. 0 blocks at once.
    pub spin_tries: u32,
    /// Longest single blocking wait; clamped to `1 ms ..= MAX_WAIT_SLICE` by the links. When a
    /// wait of this length passes without a message, the peer's liveness is checked
    /// ([`WaitStrategy::Spin`] checks it every `wait_slice` of spinning).
    pub wait_slice: Duration,
    /// Period with which the plant re-publishes its `Hello` during `connect`.
    pub hello_period: Duration,
}

impl Tuning {
    /// The default tuning with another waiting strategy.
    pub fn with_wait(wait: WaitStrategy) -> Self {
        Self {
            wait,
            ..Self::default()
        }
    }

    /// `wait_slice` within `1 ms ..= MAX_WAIT_SLICE`.
    pub fn clamped(mut self) -> Self {
        self.wait_slice = self
            .wait_slice
            .clamp(Duration::from_millis(1), MAX_WAIT_SLICE);
        self
    }
}

impl Default for Tuning {
    fn default() -> Self {
        Self {
            wait: WaitStrategy::Hybrid,
            spin_tries: 2000,
            wait_slice: MAX_WAIT_SLICE,
            hello_period: Duration::from_millis(10),
        }
    }
}

/// One side's ports of a run, as a transport provides them: what the waiting below needs.
pub(crate) trait Port {
    /// What this side sends.
    type Tx;
    /// What it receives.
    type Rx;
    /// Publishes `msg` and wakes the peer's blocked receiver.
    fn send(&mut self, msg: &Self::Tx) -> Result<(), TransportError>;
    /// The next message if one is there.
    fn try_recv(&mut self) -> Result<Option<Self::Rx>, TransportError>;
    /// Blocks until a message may have arrived or `slice` (at least [`MIN_BLOCKING_WAIT`])
    /// has passed; waking early is allowed. Returns the message if the wait itself took one.
    fn block(&mut self, slice: Duration) -> Result<Option<Self::Rx>, TransportError>;
    /// Looks at the peer's liveness: binds the peer when it is first seen, records it as gone
    /// ([`Port::peer_gone`]) when it has died or left. Inconclusive looks change nothing.
    fn check_peer(&mut self);
    /// Forgets the peer seen so far: the next one is a new peer, and the old one leaving is
    /// no longer an error.
    fn forget_peer(&mut self);
    /// Why the bound peer is gone, once it is.
    fn peer_gone(&self) -> Option<&str>;
    /// When [`Port::check_peer`] last ran.
    fn last_liveness_check(&self) -> Instant;
    /// The run id.
    fn run(&self) -> &str;
    /// This side.
    fn role(&self) -> Role;
    /// The waiting behaviour.
    fn tuning(&self) -> &Tuning;
}

fn gone<P: Port>(p: &P, detail: &str) -> TransportError {
    TransportError::PeerGone {
        run: p.run().to_owned(),
        peer: p.role().peer(),
        detail: detail.to_owned(),
    }
}

fn interrupted<P: Port>(p: &P) -> TransportError {
    TransportError::Interrupted {
        run: p.run().to_owned(),
    }
}

/// The peer stayed silent since `start`.
pub(crate) fn timeout<P: Port>(p: &P, start: Instant) -> TransportError {
    TransportError::Timeout {
        run: p.run().to_owned(),
        peer: p.role().peer(),
        waited_ms: u64::try_from(start.elapsed().as_millis()).unwrap_or(u64::MAX),
    }
}

/// Returns the next message, or `None` once `until` has passed, waiting as the port's
/// [`Tuning::wait`] says: spinning, spinning then blocking in slices, or blocking at once. A
/// slice that ends without a message (or, when spinning, every `wait_slice`) may trigger a
/// liveness check of the peer.
pub(crate) fn wait_for<P: Port>(
    p: &mut P,
    until: Instant,
) -> Result<Option<P::Rx>, TransportError> {
    if Instant::now() >= until {
        // Already late (a real-time plant behind the clock): no spinning past the deadline.
        return give_up(p);
    }
    let spin_tries = match p.tuning().wait {
        WaitStrategy::Spin => return spin_until(p, until),
        WaitStrategy::Hybrid => p.tuning().spin_tries,
        WaitStrategy::Block => 0,
    };
    for i in 0..spin_tries {
        if let Some(m) = p.try_recv()? {
            return Ok(Some(m));
        }
        if i % HYBRID_CLOCK_EVERY == HYBRID_CLOCK_EVERY - 1 {
            // The spinning phase ends at the deadline too.
            if Instant::now() >= until {
                return give_up(p);
            }
        }
        if i % HYBRID_YIELD_EVERY == HYBRID_YIELD_EVERY - 1 {
            std::thread::yield_now();
        } else {
            std::hint::spin_loop();
        }
    }
    block_until(p, until)
}

/// [`WaitStrategy::Spin`]: polls until a message arrives or `until` passes, never sleeping;
/// every [`SPIN_YIELD_EVERY`] attempts it yields, looks at the clock and, once per
/// `wait_slice`, checks that the peer is alive.
fn spin_until<P: Port>(p: &mut P, until: Instant) -> Result<Option<P::Rx>, TransportError> {
    loop {
        for _ in 0..SPIN_YIELD_EVERY {
            if let Some(m) = p.try_recv()? {
                return Ok(Some(m));
            }
            std::hint::spin_loop();
        }
        std::thread::yield_now();
        if super::stop_requested() {
            return Err(interrupted(p));
        }
        if let Some(detail) = p.peer_gone().map(str::to_owned) {
            // A message sent just before the peer left is still delivered first.
            if let Some(m) = p.try_recv()? {
                return Ok(Some(m));
            }
            return Err(gone(p, &detail));
        }
        let now = Instant::now();
        if now >= until {
            return give_up(p);
        }
        if now.duration_since(p.last_liveness_check()) >= p.tuning().wait_slice {
            p.check_peer();
        }
    }
}

/// Polls without blocking until a message arrives or `until` passes; used for the tail of a
/// wait shorter than [`MIN_BLOCKING_WAIT`].
fn poll_until<P: Port>(p: &mut P, until: Instant) -> Result<Option<P::Rx>, TransportError> {
    loop {
        for _ in 0..HYBRID_YIELD_EVERY {
            if let Some(m) = p.try_recv()? {
                return Ok(Some(m));
            }
            std::hint::spin_loop();
        }
        if Instant::now() >= until {
            return give_up(p);
        }
        std::thread::yield_now();
    }
}

/// The end of a wait whose deadline passed: a last look for a message, and the peer's
/// liveness check if one is due, so that a receiver that is always late (a real-time plant
/// behind the clock) still notices a dead peer within a wait slice.
fn give_up<P: Port>(p: &mut P) -> Result<Option<P::Rx>, TransportError> {
    if let Some(m) = p.try_recv()? {
        return Ok(Some(m));
    }
    if p.peer_gone().is_none() && p.last_liveness_check().elapsed() >= p.tuning().wait_slice {
        p.check_peer();
    }
    Ok(None)
}

/// Blocks in slices of at most `wait_slice` until a message arrives or `until` passes. A
/// slice is never shorter than [`MIN_BLOCKING_WAIT`]; a stop request ([`super::STOP`]) ends
/// the wait within one slice.
fn block_until<P: Port>(p: &mut P, until: Instant) -> Result<Option<P::Rx>, TransportError> {
    loop {
        if let Some(m) = p.try_recv()? {
            return Ok(Some(m));
        }
        if let Some(detail) = p.peer_gone().map(str::to_owned) {
            return Err(gone(p, &detail));
        }
        if super::stop_requested() {
            return Err(interrupted(p));
        }
        let now = Instant::now();
        if now >= until {
            return give_up(p);
        }
        let slice = (until - now).min(p.tuning().wait_slice);
        if slice < MIN_BLOCKING_WAIT {
            return poll_until(p, until);
        }
        if let Some(m) = p.block(slice)? {
            return Ok(Some(m));
        }
        if let Some(m) = p.try_recv()? {
            return Ok(Some(m));
        }
        if p.last_liveness_check().elapsed() >= p.tuning().wait_slice {
            p.check_peer();
        }
    }
}

/// Waits for a message until `deadline`; `Timeout` names the peer and the time waited since
/// `start` (`None`: since this call found nothing waiting). A message that is already there
/// is returned without reading the clock.
pub(crate) fn recv<P: Port>(
    p: &mut P,
    deadline: Instant,
    start: Option<Instant>,
) -> Result<P::Rx, TransportError> {
    if let Some(m) = p.try_recv()? {
        return Ok(m);
    }
    let start = start.unwrap_or_else(Instant::now);
    match wait_for(p, deadline)? {
        Some(m) => Ok(m),
        None => Err(timeout(p, start)),
    }
}

fn hello_header(hello: &Header) -> Header {
    Header {
        kind: MsgKind::Hello as u32,
        ..*hello
    }
}

fn is_kind(header: &Header, kind: MsgKind) -> bool {
    header.kind == kind as u32
}

/// What [`crate::transport::PlantLink::controller_taken_back`] does on any port: forget the
/// peer watched so far (and a loss of it already noticed), and bind the one now there if it
/// is the only one.
pub(crate) fn rebind<P: Port>(p: &mut P) {
    p.forget_peer();
    p.check_peer();
}

/// The plant's `connect`: publishes `hello` (kind forced to `Hello`) every `hello_period`
/// until a command of kind `Hello` (or `Abort`) that carries `hello.header.run_token` and a
/// non-zero controller token arrives, and returns it; other commands (stale replies, foreign
/// processes, copies of the Hello) are skipped. A controller seen before is forgotten, and one
/// that leaves while this waits is not an error: connect waits for a controller, whichever
/// comes (the hand-over from one controller to the next reconnects this way).
pub(crate) fn plant_connect<P: Port<Tx = PlantState, Rx = JointCommand>>(
    p: &mut P,
    hello: &PlantState,
    deadline: Instant,
) -> Result<JointCommand, TransportError> {
    let start = Instant::now();
    let announce = PlantState {
        header: hello_header(&hello.header),
        ..*hello
    };
    let hello = &announce.header;
    p.forget_peer();
    loop {
        p.send(&announce)?;
        let next = (Instant::now() + p.tuning().hello_period).min(deadline);
        let got = match wait_for(p, next) {
            Err(TransportError::PeerGone { .. }) => {
                p.forget_peer();
                None
            }
            other => other?,
        };
        match got {
            // A controller's token is never 0: a command with token 0 is a copy of this
            // Hello's header, not a reply.
            Some(cmd)
                if cmd.header.run_token == hello.run_token
                    && cmd.header.controller_token != 0
                    && (is_kind(&cmd.header, MsgKind::Hello)
                        || is_kind(&cmd.header, MsgKind::Abort)) =>
            {
                // A controller bound while this waited may be the one that left (at a
                // hand-over): then whoever answered is a new peer.
                if p.peer_gone().is_some() {
                    p.forget_peer();
                }
                p.check_peer();
                return Ok(cmd);
            }
            Some(_) => {}
            None if Instant::now() >= deadline => return Err(timeout(p, start)),
            None => {}
        }
    }
}

/// The controller's side of the handshake: the reply it gave the plant's `Hello`, kept to
/// answer repeated `Hello`s.
#[derive(Debug, Clone, Default)]
pub(crate) struct ControllerHandshake {
    hello_reply: Option<JointCommand>,
}

impl ControllerHandshake {
    /// Whether the plant's `Hello` has been answered.
    pub(crate) fn connected(&self) -> bool {
        self.hello_reply.is_some()
    }

    /// Waits for a state of kind `Hello`, answers it with `hello` (kind forced to `Hello`,
    /// `run_token` set to the plant's) and returns the plant's `Hello`. A state of kind
    /// `Abort` is returned as is (not answered); other states are skipped.
    pub(crate) fn connect<P: Port<Tx = JointCommand, Rx = PlantState>>(
        &mut self,
        p: &mut P,
        hello: &JointCommand,
        deadline: Instant,
    ) -> Result<PlantState, TransportError> {
        let start = Instant::now();
        loop {
            let state = recv(p, deadline, Some(start))?;
            if is_kind(&state.header, MsgKind::Hello) {
                let reply = JointCommand {
                    header: Header {
                        run_token: state.header.run_token,
                        ..hello_header(&hello.header)
                    },
                    ..*hello
                };
                // Look the plant up before replying: until it has the reply, the plant is
                // still in its `connect`, so it is certainly there now. (After the reply it
                // might already be gone, and a peer never seen cannot be missed.)
                p.check_peer();
                p.send(&reply)?;
                self.hello_reply = Some(reply);
                return Ok(state);
            }
            if is_kind(&state.header, MsgKind::Abort) {
                return Ok(state);
            }
        }
    }

    /// Returns the next state that arrives, waiting until `deadline`. Repeated `Hello`s of
    /// the plant answered in `connect` (same run token) are answered again and skipped;
    /// anything else is returned for the caller to judge.
    pub(crate) fn recv_state<P: Port<Tx = JointCommand, Rx = PlantState>>(
        &mut self,
        p: &mut P,
        deadline: Instant,
    ) -> Result<PlantState, TransportError> {
        let mut start = None;
        loop {
            let state = recv(p, deadline, start)?;
            match &self.hello_reply {
                Some(reply)
                    if is_kind(&state.header, MsgKind::Hello)
                        && state.header.run_token == reply.header.run_token =>
                {
                    p.send(reply)?;
                    start.get_or_insert_with(Instant::now);
                }
                _ => return Ok(state),
            }
        }
    }
}
