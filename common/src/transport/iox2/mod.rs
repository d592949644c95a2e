//! [`PlantLink`] and [`ControllerLink`] over iceoryx2 publish/subscribe + event services.
//!
//! One run uses four services, all named after the run id (see [`Iox2Names`] and
//! `docs/protocol.md`):
//!
//! | service                     | pattern           | payload          | writer     |
//! |-----------------------------|-------------------|------------------|------------|
//! | `cosim/<run>/state`         | publish-subscribe | [`PlantState`]   | plant      |
//! | `cosim/<run>/command`       | publish-subscribe | [`JointCommand`] | controller |
//! | `cosim/<run>/state/event`   | event             | –                | plant      |
//! | `cosim/<run>/command/event` | event             | –                | controller |
//!
//! Every publish is followed by a notification on the matching event service, so a receiver
//! that found nothing while spinning can block on its [`Listener`] instead of sleep-polling. A
//! blocked receiver wakes up at least every [`MAX_WAIT_SLICE`] to check, via the iceoryx2 node
//! list, that the peer's node (`cosim/<run>/plant` or `cosim/<run>/controller`) is still alive.
//!
//! The links are generic over the iceoryx2 service flavour: `ipc::Service` between processes,
//! `local::Service` between threads of one process (`ipc_threadsafe` / `local_threadsafe` work
//! as well when a link has to move between threads).
//!
//! iceoryx2 is configured programmatically ([`iox2_config`]): no config file is looked up, and
//! its log level is `Error` unless the environment variable `COSIM_IOX2_LOG` names another one.

use std::fmt::Debug;
use std::sync::{Once, OnceLock};
use std::time::{Duration, Instant};

use iceoryx2::identifiers::UniqueNodeId;
use iceoryx2::node::{DeadNodeView, NodeView};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::{
    CallbackProgression, Config, IceoryxSend, LogLevel, Node, NodeBuilder, NodeName, NodeState,
    ServiceName, SignalHandlingMode, ZeroCopySend,
};
use iceoryx2::service::port_factory::{event, publish_subscribe};
use iceoryx2::service::Service;

use super::{ControllerLink, PlantLink, Role, TransportError};
use crate::msg::{Header, JointCommand, MsgKind, PlantState};
use crate::wait::WaitStrategy;

type PubSubFactory<S, T> = publish_subscribe::PortFactory<S, T, ()>;
type EventFactory<S> = event::PortFactory<S>;

pub use super::{validate_run_id, MAX_RUN_ID_LEN};

/// Upper bound of one blocking wait; the peer's liveness is checked whenever one expires idle.
pub const MAX_WAIT_SLICE: Duration = Duration::from_millis(50);

/// Shortest wait handed to iceoryx2's blocking listener. A shorter remainder is polled
/// instead: iceoryx2 turns a timeout below the resolution of the socket timeout (1 µs) into
/// `SO_RCVTIMEO {0, 0}`, which means wait forever, and a wake-up costs tens of µs anyway.
pub const MIN_BLOCKING_WAIT: Duration = Duration::from_micros(100);

/// History kept for late subscribers: none (the handshake retries instead).
pub const HISTORY_SIZE: usize = 0;
/// Samples a subscriber can queue; the oldest is overwritten when full (safe overflow).
pub const SUBSCRIBER_BUFFER_SIZE: usize = 8;
/// Publishers a pub/sub service admits: one. The state service is the plant's alone and the
/// command service the controller's alone, so a second plant or controller of a run is refused
/// when it opens its publisher, before it can send anything. A restarted process gets the slot
/// of a dead one once its stale resources are removed (done at every open).
pub const MAX_PUBLISHERS: usize = 1;
/// Subscribers a pub/sub service admits (the peer, a restarted peer, and two observers).
pub const MAX_SUBSCRIBERS: usize = 4;
/// Notifiers and listeners an event service admits.
pub const MAX_EVENT_PORTS: usize = 4;
/// Nodes that may have a service of the run open at the same time.
pub const MAX_NODES: usize = 8;

/// Environment variable selecting iceoryx2's log level (`trace`, `debug`, `info`, `warn`,
/// `error` or `fatal`, case-insensitive). Unset or unknown: `error`.
pub const LOG_ENV_VAR: &str = "COSIM_IOX2_LOG";

// SAFETY: `Header`, `PlantState` and `JointCommand` are `#[repr(C)]` structs whose fields are
// only `u8`, `u16`, `u32`, `u64` and `f64` scalars and fixed-size arrays of them, with explicit
// padding (`crate::msg`'s layout tests pin every size and offset): no pointer, reference or
// heap data, so a copy in shared memory means the same in every process that maps it. The
// type names are the wire format's own, shared by every peer that declares these layouts.
#[allow(unsafe_code)]
mod zero_copy {
    use iceoryx2::prelude::ZeroCopySend;

    use crate::msg::{
        Header, JointCommand, PlantState, HEADER_TYPE_NAME, JOINT_COMMAND_TYPE_NAME,
        PLANT_STATE_TYPE_NAME,
    };

    // SAFETY: see the module comment; the name is `HEADER_TYPE_NAME`.
    unsafe impl ZeroCopySend for Header {
        unsafe fn type_name() -> &'static str {
            HEADER_TYPE_NAME
        }
    }

    // SAFETY: see the module comment; every field is a `Header` or a plain scalar array.
    unsafe impl ZeroCopySend for PlantState {
        unsafe fn type_name() -> &'static str {
            PLANT_STATE_TYPE_NAME
        }
    }

    // SAFETY: see the module comment; every field is a `Header` or a plain scalar array.
    unsafe impl ZeroCopySend for JointCommand {
        unsafe fn type_name() -> &'static str {
            JOINT_COMMAND_TYPE_NAME
        }
    }
}

/// How the links wait, per [`WaitStrategy`]: `Spin` busy-polls the subscriber, yielding the
/// CPU every [`SPIN_YIELD_EVERY`] attempts so that a peer sharing the core still runs, and
/// looks the peer up in the node list every `wait_slice`; `Hybrid` polls
/// [`Iox2Options::spin_tries`] times, then blocks on the listener in slices; `Block` blocks at
/// once (`Hybrid` with `spin_tries = 0`).
///
/// Attempts between two `yield_now` calls (and deadline/liveness checks) of
/// [`WaitStrategy::Spin`].
pub const SPIN_YIELD_EVERY: u32 = 256;

/// Attempts between two `yield_now` calls in the spinning phase of [`WaitStrategy::Hybrid`].
pub const HYBRID_YIELD_EVERY: u32 = 256;

/// Attempts between two looks at the deadline in the spinning phase of
/// [`WaitStrategy::Hybrid`].
pub const HYBRID_CLOCK_EVERY: u32 = 32;

/// Tuning of a link's waiting behaviour.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Iox2Options {
    /// How a receiver waits (default [`WaitStrategy::Hybrid`]).
    pub wait: WaitStrategy,
    /// With [`WaitStrategy::Hybrid`]: non-blocking receive attempts (with `spin_loop`, and
    /// `yield_now` every [`HYBRID_YIELD_EVERY`] attempts, a look at the deadline every
    /// [`HYBRID_CLOCK_EVERY`]) before the receiver blocks on its listener. 0 blocks at once.
    pub spin_tries: u32,
    /// Longest single blocking wait; clamped to `1 ms ..= MAX_WAIT_SLICE`. When a wait of this
    /// length passes without a message, the peer's node is looked up in the node list
    /// ([`WaitStrategy::Spin`] looks it up every `wait_slice` of spinning).
    pub wait_slice: Duration,
    /// Period with which the plant re-publishes its `Hello` during `connect`.
    pub hello_period: Duration,
}

impl Iox2Options {
    /// The default options with another waiting strategy.
    pub fn with_wait(wait: WaitStrategy) -> Self {
        Self {
            wait,
            ..Self::default()
        }
    }
}

impl Default for Iox2Options {
    fn default() -> Self {
        Self {
            wait: WaitStrategy::Hybrid,
            spin_tries: 2000,
            wait_slice: MAX_WAIT_SLICE,
            hello_period: Duration::from_millis(10),
        }
    }
}

/// The iceoryx2 service and node names of one run.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Iox2Names {
    /// The validated run id.
    pub run: String,
    /// `cosim/<run>/state`: publish-subscribe service of [`PlantState`].
    pub state: String,
    /// `cosim/<run>/command`: publish-subscribe service of [`JointCommand`].
    pub command: String,
    /// `cosim/<run>/state/event`: event service notified after each state publish.
    pub state_event: String,
    /// `cosim/<run>/command/event`: event service notified after each command publish.
    pub command_event: String,
    /// `cosim/<run>/plant`: node name of the plant.
    pub plant_node: String,
    /// `cosim/<run>/controller`: node name of the controller.
    pub controller_node: String,
}

impl Iox2Names {
    /// Validates `run` (see [`validate_run_id`]) and derives all names from it.
    pub fn new(run: &str) -> Result<Self, TransportError> {
        validate_run_id(run)?;
        Ok(Self {
            run: run.to_owned(),
            state: format!("cosim/{run}/state"),
            command: format!("cosim/{run}/command"),
            state_event: format!("cosim/{run}/state/event"),
            command_event: format!("cosim/{run}/command/event"),
            plant_node: format!("cosim/{run}/plant"),
            controller_node: format!("cosim/{run}/controller"),
        })
    }

    /// Node name of the given side.
    pub fn node(&self, role: Role) -> &str {
        match role {
            Role::Plant => &self.plant_node,
            Role::Controller => &self.controller_node,
        }
    }
}

/// The iceoryx2 configuration every link uses: the built-in defaults (`Config::default()`), so
/// no config file is searched for, except that iceoryx2's own clean-up of dead nodes (on node
/// creation and destruction, on service open) is off: the links do it, bounded in time. The first call also sets iceoryx2's log level (see
mod endpoint;
mod setup;
#[cfg(test)]
mod tests;

use endpoint::Endpoint;
pub use setup::{cleanup_dead_nodes, cleanup_dead_nodes_bounded, iox2_config, CLEANUP_WAIT};

fn hello_header(hello: &Header) -> Header {
    Header {
        kind: MsgKind::Hello as u32,
        ..*hello
    }
}

fn is_kind(header: &Header, kind: MsgKind) -> bool {
    header.kind == kind as u32
}

/// The plant's end of an iceoryx2 link: publishes [`PlantState`], receives [`JointCommand`].
pub struct Iox2PlantLink<S: Service> {
    ep: Endpoint<S, PlantState, JointCommand>,
}

impl<S: Service> Iox2PlantLink<S> {
    /// Opens the plant side of run `run_id` with default [`Iox2Options`]: validates the id,
    /// removes stale resources of dead nodes, creates node `cosim/<run>/plant` and opens or
    /// creates the run's services. The controller may start before or after.
    pub fn open(run_id: &str) -> Result<Self, TransportError> {
        Self::open_with(run_id, &Iox2Options::default())
    }

    /// Like [`Iox2PlantLink::open`] with explicit options.
    pub fn open_with(run_id: &str, opts: &Iox2Options) -> Result<Self, TransportError> {
        Ok(Self {
            ep: Endpoint::open(run_id, Role::Plant, opts)?,
        })
    }

    /// The names this link uses.
    pub fn names(&self) -> &Iox2Names {
        &self.ep.names
    }
}

impl<S: Service> std::fmt::Debug for Iox2PlantLink<S> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Iox2PlantLink")
            .field("run", &self.ep.names.run)
            .finish_non_exhaustive()
    }
}

impl<S: Service> PlantLink for Iox2PlantLink<S> {
    /// Publishes `hello` (kind forced to `Hello`) every `hello_period` until a command of kind
    /// `Hello` (or `Abort`) that carries `hello.header.run_token` and a non-zero controller
    /// token arrives, and returns it; other commands (stale replies, foreign processes, copies
    /// of the Hello) are skipped. A controller seen before is forgotten, and one that leaves
    /// while this waits is not an error: connect waits for a controller, whichever comes
    /// (the hand-over from one controller to the next reconnects this way).
    fn connect(
        &mut self,
        hello: &PlantState,
        deadline: Instant,
    ) -> Result<JointCommand, TransportError> {
        let start = Instant::now();
        let announce = PlantState {
            header: hello_header(&hello.header),
            ..*hello
        };
        let hello = &announce.header;
        self.ep.forget_peer();
        loop {
            self.ep.send(&announce)?;
            let next = (Instant::now() + self.ep.opts.hello_period).min(deadline);
            let got = match self.ep.wait_for(next) {
                Err(TransportError::PeerGone { .. }) => {
                    self.ep.forget_peer();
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
                    self.ep.check_peer();
                    return Ok(cmd);
                }
                Some(_) => {}
                None if Instant::now() >= deadline => return Err(self.ep.timeout(start)),
                None => {}
            }
        }
    }

    fn send_state(&mut self, state: &PlantState) -> Result<(), TransportError> {
        self.ep.send(state)
    }

    fn recv_command(&mut self, deadline: Instant) -> Result<JointCommand, TransportError> {
        self.ep.recv(deadline, None)
    }
}

/// The controller's end of an iceoryx2 link: receives [`PlantState`], publishes
/// [`JointCommand`].
pub struct Iox2ControllerLink<S: Service> {
    ep: Endpoint<S, JointCommand, PlantState>,
    /// The reply to the plant's `Hello`, kept to answer repeated `Hello`s.
    hello_reply: Option<JointCommand>,
}

impl<S: Service> Iox2ControllerLink<S> {
    /// Opens the controller side of run `run_id` with default [`Iox2Options`]: validates the
    /// id, removes stale resources of dead nodes, creates node `cosim/<run>/controller` and
    /// opens or creates the run's services. The plant may start before or after.
    pub fn open(run_id: &str) -> Result<Self, TransportError> {
        Self::open_with(run_id, &Iox2Options::default())
    }

    /// Like [`Iox2ControllerLink::open`] with explicit options.
    pub fn open_with(run_id: &str, opts: &Iox2Options) -> Result<Self, TransportError> {
        Ok(Self {
            ep: Endpoint::open(run_id, Role::Controller, opts)?,
            hello_reply: None,
        })
    }

    /// The names this link uses.
    pub fn names(&self) -> &Iox2Names {
        &self.ep.names
    }
}

impl<S: Service> std::fmt::Debug for Iox2ControllerLink<S> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Iox2ControllerLink")
            .field("run", &self.ep.names.run)
            .field("connected", &self.hello_reply.is_some())
            .finish_non_exhaustive()
    }
}

impl<S: Service> ControllerLink for Iox2ControllerLink<S> {
    /// Waits for a state of kind `Hello`, answers it with `hello` (kind forced to `Hello`,
    /// `run_token` set to the plant's) and returns the plant's `Hello`. A state of kind
    /// `Abort` is returned as is (not answered); other states are skipped.
    fn connect(
        &mut self,
        hello: &JointCommand,
        deadline: Instant,
    ) -> Result<PlantState, TransportError> {
        let start = Instant::now();
        loop {
            let state = self.ep.recv(deadline, Some(start))?;
            if is_kind(&state.header, MsgKind::Hello) {
                let reply = JointCommand {
                    header: Header {
                        run_token: state.header.run_token,
                        ..hello_header(&hello.header)
                    },
                    ..*hello
                };
                // Look the plant's node up before replying: until it has the reply, the plant
                // is still in its `connect`, so it is certainly listed now. (After the reply it
                // might already be gone, and a node never seen cannot be missed.)
                self.ep.check_peer();
                self.ep.send(&reply)?;
                self.hello_reply = Some(reply);
                return Ok(state);
            }
            if is_kind(&state.header, MsgKind::Abort) {
                return Ok(state);
            }
        }
    }

    fn recv_state(&mut self, deadline: Instant) -> Result<PlantState, TransportError> {
        let mut start = None;
        loop {
            let state = self.ep.recv(deadline, start)?;
            match &self.hello_reply {
                Some(reply)
                    if is_kind(&state.header, MsgKind::Hello)
                        && state.header.run_token == reply.header.run_token =>
                {
                    self.ep.send(reply)?;
                    start.get_or_insert_with(Instant::now);
                }
                _ => return Ok(state),
            }
        }
    }

    fn send_command(&mut self, cmd: &JointCommand) -> Result<(), TransportError> {
        self.ep.send(cmd)
    }
}
