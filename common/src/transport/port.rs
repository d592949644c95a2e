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

#[cfg(test)]
mod tests {
    //! The waiting and the handshake on a port of the tests' own: messages arrive at the
    //! receive attempt or the time a test says, the peer leaves when it says, and every call
    //! the functions above make of the port is recorded, so that what they do is checked
    //! exactly, without a transport's timing in the way.

    use super::*;
    use std::collections::VecDeque;

    /// What the functions under test asked of the port, in order.
    #[derive(Debug, Clone, PartialEq)]
    enum Call {
        Send,
        TryRecv,
        Block(Duration),
        Check,
        Forget,
    }

    /// A reply the port's peer gives to the `n`-th message sent (0-based).
    type Replies<Tx, Rx> = Box<dyn FnMut(usize, &Tx) -> Vec<Rx>>;

    struct TestPort<Tx, Rx> {
        role: Role,
        tuning: Tuning,
        /// Messages there to be received.
        inbox: VecDeque<Rx>,
        /// Messages that arrive at the receive attempt of the given number (1-based).
        at_try: VecDeque<(u64, Rx)>,
        /// Messages that arrive at a time.
        at_time: VecDeque<(Instant, Rx)>,
        replies: Option<Replies<Tx, Rx>>,
        sent: Vec<Tx>,
        calls: Vec<Call>,
        tries: u64,
        /// The peer is there until then (for ever: `None`).
        peer_leaves_at: Option<Instant>,
        bound: bool,
        gone: Option<String>,
        last_check: Instant,
    }

    const GONE_DETAIL: &str = "the test's peer left";

    impl<Tx, Rx> TestPort<Tx, Rx> {
        fn new(role: Role, tuning: Tuning) -> Self {
            Self {
                role,
                tuning,
                inbox: VecDeque::new(),
                at_try: VecDeque::new(),
                at_time: VecDeque::new(),
                replies: None,
                sent: Vec::new(),
                calls: Vec::new(),
                tries: 0,
                peer_leaves_at: None,
                bound: false,
                gone: None,
                last_check: Instant::now(),
            }
        }

        fn count(&self, f: impl Fn(&Call) -> bool) -> usize {
            self.calls.iter().filter(|c| f(c)).count()
        }

        fn blocks(&self) -> Vec<Duration> {
            self.calls
                .iter()
                .filter_map(|c| match c {
                    Call::Block(d) => Some(*d),
                    _ => None,
                })
                .collect()
        }

        fn arrivals(&mut self) {
            while self.at_try.front().is_some_and(|(n, _)| *n <= self.tries) {
                let (_, m) = self.at_try.pop_front().expect("front");
                self.inbox.push_back(m);
            }
            let now = Instant::now();
            while self.at_time.front().is_some_and(|(t, _)| *t <= now) {
                let (_, m) = self.at_time.pop_front().expect("front");
                self.inbox.push_back(m);
            }
        }
    }

    impl<Tx: Copy, Rx> Port for TestPort<Tx, Rx> {
        type Tx = Tx;
        type Rx = Rx;

        fn send(&mut self, msg: &Tx) -> Result<(), TransportError> {
            self.calls.push(Call::Send);
            let n = self.sent.len();
            self.sent.push(*msg);
            if let Some(replies) = self.replies.as_mut() {
                let answer = replies(n, msg);
                self.inbox.extend(answer);
            }
            Ok(())
        }

        fn try_recv(&mut self) -> Result<Option<Rx>, TransportError> {
            self.calls.push(Call::TryRecv);
            self.tries += 1;
            self.arrivals();
            Ok(self.inbox.pop_front())
        }

        fn block(&mut self, slice: Duration) -> Result<Option<Rx>, TransportError> {
            self.calls.push(Call::Block(slice));
            let mut until = Instant::now() + slice;
            if let Some((t, _)) = self.at_time.front() {
                until = until.min(*t);
            }
            std::thread::sleep(until.saturating_duration_since(Instant::now()));
            Ok(None)
        }

        fn check_peer(&mut self) {
            self.calls.push(Call::Check);
            self.last_check = Instant::now();
            let there = self.peer_leaves_at.is_none_or(|t| Instant::now() < t);
            match (self.bound, there) {
                (true, false) => self.gone = Some(GONE_DETAIL.into()),
                (false, true) => self.bound = true,
                _ => {}
            }
        }

        fn forget_peer(&mut self) {
            self.calls.push(Call::Forget);
            self.bound = false;
            self.gone = None;
        }

        fn peer_gone(&self) -> Option<&str> {
            self.gone.as_deref()
        }

        fn last_liveness_check(&self) -> Instant {
            self.last_check
        }

        fn run(&self) -> &str {
            "port-test"
        }

        fn role(&self) -> Role {
            self.role
        }

        fn tuning(&self) -> &Tuning {
            &self.tuning
        }
    }

    type PlantPort = TestPort<PlantState, JointCommand>;
    type ControllerPort = TestPort<JointCommand, PlantState>;

    fn tuning(wait: WaitStrategy, slice_ms: u64) -> Tuning {
        Tuning {
            wait,
            spin_tries: 100,
            wait_slice: Duration::from_millis(slice_ms),
            hello_period: Duration::from_millis(5),
        }
    }

    fn plant_port(wait: WaitStrategy) -> PlantPort {
        TestPort::new(Role::Plant, tuning(wait, 5))
    }

    fn plant_hello() -> Header {
        Header {
            protocol: crate::msg::PROTOCOL_VERSION,
            kind: MsgKind::Hello as u32,
            dof: 3,
            task_dim: 2,
            dt_ns: 1_000_000,
            model_hash: 7,
            run_token: 0x5eed,
            ..Header::default()
        }
    }

    fn command(kind: MsgKind, step: u64) -> JointCommand {
        JointCommand::zeroed(Header {
            kind: kind as u32,
            step,
            run_token: 0x5eed,
            controller_token: 0xc0de,
            ..plant_hello()
        })
    }

    fn state(kind: MsgKind, step: u64, run_token: u64) -> PlantState {
        PlantState::zeroed(Header {
            kind: kind as u32,
            step,
            run_token,
            ..plant_hello()
        })
    }

    fn expect_timeout(e: TransportError, peer: Role, at_least: Duration) {
        match e {
            TransportError::Timeout {
                run,
                peer: p,
                waited_ms,
            } => {
                assert_eq!(run, "port-test");
                assert_eq!(p, peer, "the timeout names the wrong side");
                assert!(
                    u128::from(waited_ms) >= at_least.as_millis(),
                    "waited {waited_ms} ms, asked for {at_least:?}"
                );
            }
            e => panic!("expected a timeout naming the {peer}, got {e}"),
        }
    }

    #[test]
    fn a_message_already_there_is_returned_without_waiting_under_every_strategy() {
        for wait in WaitStrategy::ALL {
            let mut p = plant_port(wait);
            p.inbox.push_back(command(MsgKind::Step, 3));
            // Even with the deadline already passed.
            let got = recv(&mut p, Instant::now() - Duration::from_millis(1), None).unwrap();
            assert_eq!(got.header.step, 3);
            assert_eq!(p.calls, vec![Call::TryRecv], "{wait}");
        }
    }

    #[test]
    fn hybrid_polls_its_spin_tries_before_it_blocks() {
        let mut p = plant_port(WaitStrategy::Hybrid);
        p.tuning.spin_tries = 40;
        let e = recv(&mut p, Instant::now() + Duration::from_millis(20), None).unwrap_err();
        expect_timeout(e, Role::Controller, Duration::from_millis(20));
        let first_block = p
            .calls
            .iter()
            .position(|c| matches!(c, Call::Block(_)))
            .expect("hybrid blocks once its spinning is over");
        // recv's own look, the 40 spin tries, then block_until's look before the first wait.
        let tries_before = p.calls[..first_block]
            .iter()
            .filter(|c| **c == Call::TryRecv)
            .count();
        assert_eq!(tries_before, 1 + 40 + 1);
    }

    #[test]
    fn a_message_found_while_spinning_is_returned_without_blocking() {
        let mut p = plant_port(WaitStrategy::Hybrid);
        p.at_try.push_back((30, command(MsgKind::Step, 1)));
        let got = recv(&mut p, Instant::now() + Duration::from_secs(5), None).unwrap();
        assert_eq!(got.header.step, 1);
        assert_eq!(p.tries, 30);
        assert!(p.blocks().is_empty(), "{:?}", p.calls);
    }

    #[test]
    fn block_waits_at_once_in_slices_no_longer_than_the_wait_slice() {
        let mut p = plant_port(WaitStrategy::Block);
        let asked = Duration::from_millis(23);
        let e = recv(&mut p, Instant::now() + asked, None).unwrap_err();
        expect_timeout(e, Role::Controller, asked);
        // No spinning: recv's look, then block_until's, then the first wait.
        assert_eq!(
            &p.calls[..3],
            &[
                Call::TryRecv,
                Call::TryRecv,
                Call::Block(Duration::from_millis(5))
            ]
        );
        let blocks = p.blocks();
        assert!(blocks.len() >= 4, "{blocks:?}");
        for b in &blocks {
            assert!(
                *b <= Duration::from_millis(5) && *b >= MIN_BLOCKING_WAIT,
                "{blocks:?}"
            );
        }
        // The slices together cover the wait and not much more.
        let total: Duration = blocks.iter().sum();
        assert!(total <= asked + Duration::from_millis(1), "{blocks:?}");
    }

    #[test]
    fn a_remainder_shorter_than_the_minimum_blocking_wait_is_polled_not_blocked() {
        // iceoryx2 waits for ever when given a timeout below a microsecond: such a wait must
        // never reach the transport.
        for wait in [WaitStrategy::Block, WaitStrategy::Hybrid] {
            let mut p = plant_port(wait);
            p.tuning.spin_tries = 0;
            let e = recv(&mut p, Instant::now() + MIN_BLOCKING_WAIT / 4, None).unwrap_err();
            expect_timeout(e, Role::Controller, Duration::ZERO);
            assert!(p.blocks().is_empty(), "{wait}: {:?}", p.blocks());
        }
        // A message arriving in that tail is still taken.
        let mut p = plant_port(WaitStrategy::Block);
        p.at_try.push_back((5, command(MsgKind::Step, 9)));
        let got = recv(&mut p, Instant::now() + MIN_BLOCKING_WAIT / 2, None);
        assert_eq!(got.unwrap().header.step, 9);
        assert!(p.blocks().is_empty());
    }

    #[test]
    fn a_message_arriving_during_a_blocked_wait_ends_it_early() {
        let mut p = plant_port(WaitStrategy::Block);
        p.at_time.push_back((
            Instant::now() + Duration::from_millis(12),
            command(MsgKind::Step, 4),
        ));
        let t0 = Instant::now();
        let got = recv(&mut p, t0 + Duration::from_secs(5), None).unwrap();
        assert_eq!(got.header.step, 4);
        assert!(t0.elapsed() < Duration::from_secs(1), "{:?}", t0.elapsed());
    }

    #[test]
    fn spin_never_blocks_yet_honours_its_deadline_and_checks_the_peer_every_slice() {
        let mut p = plant_port(WaitStrategy::Spin);
        p.bound = true;
        let asked = Duration::from_millis(40);
        let t0 = Instant::now();
        let e = recv(&mut p, t0 + asked, None).unwrap_err();
        let took = t0.elapsed();
        expect_timeout(e, Role::Controller, asked);
        assert!(took < asked + Duration::from_millis(500), "{took:?}");
        assert!(p.blocks().is_empty());
        assert!(p.tries > 100, "spinning polls: {} tries", p.tries);
        // One look per 5 ms slice: about 8 in 40 ms, at least a few even on a loaded machine,
        // and never one per attempt.
        let checks = p.count(|c| *c == Call::Check) as u64;
        assert!((2..=12).contains(&checks), "{checks} liveness checks");
    }

    #[test]
    fn a_blocked_wait_checks_the_peer_after_each_idle_slice() {
        let mut p = plant_port(WaitStrategy::Block);
        p.bound = true;
        let _ = recv(&mut p, Instant::now() + Duration::from_millis(30), None).unwrap_err();
        let checks = p.count(|c| *c == Call::Check);
        let blocks = p.blocks().len();
        assert!(checks >= 3, "{checks} checks in {blocks} slices");
        assert!(checks <= blocks + 1, "{checks} checks in {blocks} slices");
    }

    #[test]
    fn a_peer_that_leaves_ends_the_wait_with_peer_gone_under_every_strategy() {
        for wait in WaitStrategy::ALL {
            let mut p = plant_port(wait);
            p.bound = true;
            p.peer_leaves_at = Some(Instant::now() + Duration::from_millis(15));
            let t0 = Instant::now();
            match recv(&mut p, t0 + Duration::from_secs(5), None) {
                Err(TransportError::PeerGone { run, peer, detail }) => {
                    assert_eq!(run, "port-test");
                    assert_eq!(peer, Role::Controller, "{wait}");
                    assert_eq!(detail, GONE_DETAIL);
                }
                other => panic!("{wait}: expected PeerGone, got {other:?}"),
            }
            // Within a few slices of leaving, not at the deadline.
            assert!(
                t0.elapsed() < Duration::from_secs(1),
                "{wait}: {:?}",
                t0.elapsed()
            );
        }
    }

    #[test]
    fn a_message_sent_before_the_peer_left_is_delivered_before_peer_gone() {
        for wait in WaitStrategy::ALL {
            let mut p = plant_port(wait);
            p.bound = true;
            p.gone = Some(GONE_DETAIL.into());
            p.inbox.push_back(command(MsgKind::Step, 5));
            let deadline = Instant::now() + Duration::from_secs(5);
            assert_eq!(recv(&mut p, deadline, None).unwrap().header.step, 5);
            assert!(
                matches!(
                    recv(&mut p, deadline, None),
                    Err(TransportError::PeerGone { .. })
                ),
                "{wait}"
            );
        }
    }

    #[test]
    fn a_peer_never_seen_is_not_reported_gone_and_the_wait_times_out() {
        let mut p = plant_port(WaitStrategy::Block);
        // The peer left before it was ever bound: nobody to miss.
        p.peer_leaves_at = Some(Instant::now());
        let e = recv(&mut p, Instant::now() + Duration::from_millis(20), None).unwrap_err();
        expect_timeout(e, Role::Controller, Duration::from_millis(20));
    }

    #[test]
    fn a_late_receiver_still_checks_the_peer_once_a_slice_has_passed() {
        // A real-time plant behind the clock calls with deadlines already passed: it must
        // still notice a dead peer.
        let mut p = plant_port(WaitStrategy::Block);
        p.bound = true;
        p.peer_leaves_at = Some(Instant::now());
        p.last_check = Instant::now() - Duration::from_secs(1);
        let e = recv(&mut p, Instant::now() - Duration::from_millis(1), None).unwrap_err();
        expect_timeout(e, Role::Controller, Duration::ZERO);
        assert_eq!(p.count(|c| *c == Call::Check), 1);
        assert!(p.blocks().is_empty());
        // The next call reports the loss.
        let e = recv(&mut p, Instant::now() + Duration::from_secs(5), None).unwrap_err();
        assert!(matches!(e, TransportError::PeerGone { .. }), "{e}");
        // A check just made is not repeated by the next late call.
        let mut q = plant_port(WaitStrategy::Block);
        q.last_check = Instant::now();
        let _ = recv(&mut q, Instant::now() - Duration::from_millis(1), None).unwrap_err();
        assert_eq!(q.count(|c| *c == Call::Check), 0);
    }

    #[test]
    fn a_timeout_names_the_other_side_and_counts_from_the_given_start() {
        let mut p: ControllerPort = TestPort::new(Role::Controller, tuning(WaitStrategy::Block, 5));
        let start = Instant::now() - Duration::from_millis(200);
        let e = recv(
            &mut p,
            Instant::now() + Duration::from_millis(10),
            Some(start),
        )
        .unwrap_err();
        assert!(e.to_string().contains("plant"), "{e}");
        expect_timeout(e, Role::Plant, Duration::from_millis(210));
    }

    /// Environment variable telling [`stop_request_child`] to run.
    const STOP_CHILD_ENV: &str = "COSIM_PORT_TEST_STOP_CHILD";

    /// A stop request ends every strategy's wait within a slice. [`super::super::STOP`] is one
    /// per process and would interrupt the waits of every other test of this binary, so the
    /// check runs in a child process: this test binary, running only
    /// [`stop_request_child`].
    #[test]
    fn a_stop_request_ends_every_wait_within_a_slice() {
        let exe = std::env::current_exe().expect("test binary path");
        let out = std::process::Command::new(exe)
            .args([
                "--exact",
                "transport::port::tests::stop_request_child",
                "--ignored",
                "--nocapture",
                "--test-threads=1",
            ])
            .env(STOP_CHILD_ENV, "1")
            .output()
            .expect("run the child");
        let stdout = String::from_utf8_lossy(&out.stdout);
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(out.status.success(), "child failed:\n{stdout}\n{stderr}");
        // The child really ran the check (it prints this line at its end).
        assert!(stdout.contains("stop checked for 3 strategies"), "{stdout}");
    }

    /// The child of [`a_stop_request_ends_every_wait_within_a_slice`]: sets the stop flag and
    /// waits under each strategy with a distant deadline. Does nothing when run directly.
    #[test]
    #[ignore = "run in a child process by a_stop_request_ends_every_wait_within_a_slice"]
    fn stop_request_child() {
        if std::env::var_os(STOP_CHILD_ENV).is_none() {
            return;
        }
        super::super::STOP.store(true, std::sync::atomic::Ordering::Relaxed);
        for wait in WaitStrategy::ALL {
            let mut p = plant_port(wait);
            p.bound = true;
            let t0 = Instant::now();
            match recv(&mut p, t0 + Duration::from_secs(10), None) {
                Err(TransportError::Interrupted { run }) => assert_eq!(run, "port-test"),
                other => panic!("{wait}: expected Interrupted, got {other:?}"),
            }
            assert!(
                t0.elapsed() < Duration::from_secs(1),
                "{wait}: {:?}",
                t0.elapsed()
            );
        }
        println!("stop checked for 3 strategies");
    }

    #[test]
    fn the_plant_announces_hello_every_period_until_a_controller_answers() {
        let mut p = plant_port(WaitStrategy::Block);
        // Answer the fifth announcement.
        p.replies = Some(Box::new(|n, _| {
            if n == 4 {
                vec![command(MsgKind::Hello, 0)]
            } else {
                vec![]
            }
        }));
        // Given with another kind: what goes out is a Hello all the same.
        let given = state(MsgKind::Step, 0, 0x5eed);
        let t0 = Instant::now();
        let reply = plant_connect(&mut p, &given, t0 + Duration::from_secs(5)).unwrap();
        assert_eq!(reply, command(MsgKind::Hello, 0));
        assert_eq!(p.sent.len(), 5);
        for s in &p.sent {
            assert_eq!(s.header.msg_kind(), Some(MsgKind::Hello));
            assert_eq!(s.header.run_token, 0x5eed);
        }
        // Four periods of 5 ms passed between the first and the fifth.
        assert!(
            t0.elapsed() >= Duration::from_millis(20),
            "{:?}",
            t0.elapsed()
        );
        // The controller that answered is bound.
        assert!(p.bound);
        assert_eq!(p.calls.first(), Some(&Call::Forget));
    }

    #[test]
    fn the_plant_skips_stale_foreign_and_copied_replies_and_takes_an_abort() {
        let wrong_run = {
            let mut c = command(MsgKind::Hello, 0);
            c.header.run_token = 0xbad;
            c
        };
        let copy_of_own_hello = {
            let mut c = command(MsgKind::Hello, 0);
            c.header.controller_token = 0;
            c
        };
        let a_step = command(MsgKind::Step, 0);
        let abort = command(MsgKind::Abort, 0);
        let mut p = plant_port(WaitStrategy::Hybrid);
        p.inbox
            .extend([wrong_run, copy_of_own_hello, a_step, abort]);
        let got = plant_connect(
            &mut p,
            &state(MsgKind::Hello, 0, 0x5eed),
            Instant::now() + Duration::from_secs(5),
        )
        .unwrap();
        assert_eq!(got, abort);
        assert!(p.inbox.is_empty());
    }

    #[test]
    fn the_plant_s_connect_times_out_naming_the_controller_and_keeps_announcing() {
        let mut p = plant_port(WaitStrategy::Hybrid);
        let asked = Duration::from_millis(60);
        let e = plant_connect(
            &mut p,
            &state(MsgKind::Hello, 0, 0x5eed),
            Instant::now() + asked,
        )
        .unwrap_err();
        expect_timeout(e, Role::Controller, asked);
        // Every 5 ms: about 12 announcements, more than a few even on a loaded machine.
        assert!(p.sent.len() >= 4, "{} announcements", p.sent.len());
    }

    #[test]
    fn a_controller_leaving_during_the_plant_s_connect_is_no_error() {
        // A hand-over: a controller seen while the plant announces leaves, and the next one
        // answers later.
        let mut p = plant_port(WaitStrategy::Block);
        let t0 = Instant::now();
        p.peer_leaves_at = Some(t0 + Duration::from_millis(30));
        p.at_time
            .push_back((t0 + Duration::from_millis(80), command(MsgKind::Hello, 0)));
        let got = plant_connect(
            &mut p,
            &state(MsgKind::Hello, 0, 0x5eed),
            t0 + Duration::from_secs(5),
        )
        .unwrap();
        assert_eq!(got, command(MsgKind::Hello, 0));
        // Forgotten at the start and again when the one seen left.
        assert!(p.count(|c| *c == Call::Forget) >= 2, "{:?}", p.calls);
        assert!(p.gone.is_none(), "the leaver is forgotten: {:?}", p.gone);
    }

    #[test]
    fn the_controller_answers_the_plant_s_hello_with_its_own_under_the_plant_s_token() {
        let mut p: ControllerPort =
            TestPort::new(Role::Controller, tuning(WaitStrategy::Hybrid, 5));
        // A stale step of an earlier run comes first and is skipped.
        p.inbox.push_back(state(MsgKind::Step, 7, 0x01d));
        p.inbox.push_back(state(MsgKind::Hello, 0, 0x5eed));
        let mut hs = ControllerHandshake::default();
        assert!(!hs.connected());
        // Given with another kind and no run token.
        let mine = JointCommand::zeroed(Header {
            kind: MsgKind::Step as u32,
            run_token: 0,
            controller_token: 0xc0de,
            ..plant_hello()
        });
        let plant = hs
            .connect(&mut p, &mine, Instant::now() + Duration::from_secs(5))
            .unwrap();
        assert_eq!(plant, state(MsgKind::Hello, 0, 0x5eed));
        assert!(hs.connected());
        assert_eq!(p.sent.len(), 1);
        let reply = p.sent[0].header;
        assert_eq!(reply.msg_kind(), Some(MsgKind::Hello));
        assert_eq!(reply.run_token, 0x5eed);
        assert_eq!(reply.controller_token, 0xc0de);
        // The plant is looked up before the reply (after it, it may already be gone).
        let check = p.calls.iter().position(|c| *c == Call::Check).unwrap();
        let send = p.calls.iter().position(|c| *c == Call::Send).unwrap();
        assert!(check < send, "{:?}", p.calls);
        assert!(p.bound);
    }

    #[test]
    fn the_controller_returns_an_abort_unanswered() {
        let mut p: ControllerPort = TestPort::new(Role::Controller, tuning(WaitStrategy::Block, 5));
        p.inbox.push_back(state(MsgKind::Abort, 0, 0x5eed));
        let mut hs = ControllerHandshake::default();
        let got = hs
            .connect(
                &mut p,
                &JointCommand::zeroed(plant_hello()),
                Instant::now() + Duration::from_secs(5),
            )
            .unwrap();
        assert_eq!(got.header.msg_kind(), Some(MsgKind::Abort));
        assert!(p.sent.is_empty());
        assert!(!hs.connected());
    }

    #[test]
    fn the_controller_s_connect_times_out_naming_the_plant_counting_skipped_states() {
        let mut p: ControllerPort = TestPort::new(Role::Controller, tuning(WaitStrategy::Block, 5));
        let t0 = Instant::now();
        p.at_time.push_back((
            t0 + Duration::from_millis(20),
            state(MsgKind::Step, 1, 0x5eed),
        ));
        let e = ControllerHandshake::default()
            .connect(
                &mut p,
                &JointCommand::zeroed(plant_hello()),
                t0 + Duration::from_millis(50),
            )
            .unwrap_err();
        // The whole wait, not only what followed the skipped step.
        expect_timeout(e, Role::Plant, Duration::from_millis(50));
    }

    #[test]
    fn repeated_hellos_of_the_same_run_are_answered_again_and_skipped() {
        let mut p: ControllerPort =
            TestPort::new(Role::Controller, tuning(WaitStrategy::Hybrid, 5));
        p.inbox.push_back(state(MsgKind::Hello, 0, 0x5eed));
        let mut hs = ControllerHandshake::default();
        let deadline = Instant::now() + Duration::from_secs(5);
        hs.connect(&mut p, &command(MsgKind::Hello, 0), deadline)
            .unwrap();
        p.inbox.extend([
            state(MsgKind::Hello, 0, 0x5eed),
            state(MsgKind::Hello, 0, 0x5eed),
            state(MsgKind::Step, 0, 0x5eed),
            // Another plant's Hello (a new run token) is the caller's to judge.
            state(MsgKind::Hello, 0, 0x07e),
        ]);
        let got = hs.recv_state(&mut p, deadline).unwrap();
        assert_eq!(got.header.msg_kind(), Some(MsgKind::Step));
        assert_eq!(
            p.sent.len(),
            3,
            "the reply, and once more per repeated Hello"
        );
        assert_eq!(p.sent[1], p.sent[0]);
        assert_eq!(p.sent[2], p.sent[0]);
        let other = hs.recv_state(&mut p, deadline).unwrap();
        assert_eq!(other.header.run_token, 0x07e);
        assert_eq!(p.sent.len(), 3);
    }

    #[test]
    fn before_connecting_the_controller_returns_a_hello_to_its_caller() {
        let mut p: ControllerPort = TestPort::new(Role::Controller, tuning(WaitStrategy::Block, 5));
        p.inbox.push_back(state(MsgKind::Hello, 0, 0x5eed));
        let got = ControllerHandshake::default()
            .recv_state(&mut p, Instant::now() + Duration::from_secs(5))
            .unwrap();
        assert_eq!(got.header.msg_kind(), Some(MsgKind::Hello));
        assert!(p.sent.is_empty());
    }

    #[test]
    fn rebinding_forgets_the_peer_and_binds_the_one_now_there() {
        let mut p = plant_port(WaitStrategy::Block);
        p.bound = true;
        p.gone = Some(GONE_DETAIL.into());
        rebind(&mut p);
        assert_eq!(p.calls, vec![Call::Forget, Call::Check]);
        assert!(p.bound);
        assert!(p.gone.is_none());
    }

    #[test]
    fn the_wait_slice_is_clamped_to_one_millisecond_and_the_maximum_slice() {
        let clamp = |ms| {
            Tuning {
                wait_slice: Duration::from_millis(ms),
                ..Tuning::default()
            }
            .clamped()
            .wait_slice
        };
        assert_eq!(clamp(0), Duration::from_millis(1));
        assert_eq!(clamp(20), Duration::from_millis(20));
        assert_eq!(clamp(10_000), MAX_WAIT_SLICE);
        assert_eq!(Tuning::default().wait_slice, MAX_WAIT_SLICE);
    }
}
