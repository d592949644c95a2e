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

/// Longest accepted run id, in bytes.
pub const MAX_RUN_ID_LEN: usize = 64;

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

/// Checks that `run` is usable in service names: 1 to [`MAX_RUN_ID_LEN`] characters out of
/// `A-Z a-z 0-9 _ -`.
pub fn validate_run_id(run: &str) -> Result<(), TransportError> {
    let fail = |reason: String| {
        Err(TransportError::InvalidRunId {
            run: run.to_owned(),
            reason,
        })
    };
    if run.is_empty() {
        return fail("it is empty".into());
    }
    if run.len() > MAX_RUN_ID_LEN {
        return fail(format!(
            "it has {} bytes, at most {MAX_RUN_ID_LEN} are allowed",
            run.len()
        ));
    }
    if let Some(c) = run
        .chars()
        .find(|c| !(c.is_ascii_alphanumeric() || *c == '_' || *c == '-'))
    {
        return fail(format!(
            "character {c:?} is not allowed (only A-Z, a-z, 0-9, '_' and '-')"
        ));
    }
    Ok(())
}

/// The iceoryx2 configuration every link uses: the built-in defaults (`Config::default()`), so
/// no config file is searched for, except that iceoryx2's own clean-up of dead nodes (on node
/// creation and destruction, on service open) is off: the links do it, bounded in time. The first call also sets iceoryx2's log level (see
/// [`LOG_ENV_VAR`]); later calls return the same configuration.
pub fn iox2_config() -> &'static Config {
    static LOG_LEVEL: Once = Once::new();
    static CONFIG: OnceLock<Config> = OnceLock::new();
    LOG_LEVEL.call_once(|| {
        let level = std::env::var(LOG_ENV_VAR)
            .ok()
            .and_then(|v| parse_log_level(&v))
            .unwrap_or(LogLevel::Error);
        iceoryx2::prelude::set_log_level(level);
    });
    CONFIG.get_or_init(|| {
        let mut c = Config::default();
        // iceoryx2 removes dead nodes' resources itself when a node is created or dropped and
        // when a service is opened, and can then wait forever (see
        // `cleanup_dead_nodes_bounded`). The links do that clean-up themselves, bounded.
        c.global.node.cleanup_dead_nodes_on_creation = false;
        c.global.node.cleanup_dead_nodes_on_destruction = false;
        c.global.service.cleanup_dead_nodes_on_open = false;
        c
    })
}

fn parse_log_level(v: &str) -> Option<LogLevel> {
    match v.trim().to_ascii_lowercase().as_str() {
        "trace" => Some(LogLevel::Trace),
        "debug" => Some(LogLevel::Debug),
        "info" => Some(LogLevel::Info),
        "warn" | "warning" => Some(LogLevel::Warn),
        "error" => Some(LogLevel::Error),
        "fatal" => Some(LogLevel::Fatal),
        _ => None,
    }
}

/// Removes the stale resources of every dead iceoryx2 node of flavour `S` (a process that was
/// killed before it could clean up). Best effort: nodes that cannot be cleaned (permissions,
/// cleaned concurrently by another process) are skipped. Returns how many were cleaned.
pub fn cleanup_dead_nodes<S: Service>() -> usize {
    let mut dead: Vec<DeadNodeView<S>> = Vec::new();
    let listed = Node::<S>::list(iox2_config(), |state| {
        if let NodeState::Dead(view) = state {
            dead.push(view);
        }
        CallbackProgression::Continue
    });
    if listed.is_err() {
        return 0;
    }
    dead.into_iter()
        .map(DeadNodeView::try_remove_stale_resources)
        .filter(Result::is_ok)
        .count()
}

/// Dead peer nodes this process has already reported (see `check_peer`).
static REPORTED_DEAD: std::sync::Mutex<Vec<UniqueNodeId>> = std::sync::Mutex::new(Vec::new());

/// Longest a link waits for the clean-up of dead nodes before it goes on without it.
pub const CLEANUP_WAIT: Duration = Duration::from_millis(200);

/// [`cleanup_dead_nodes`] on a helper thread, waited for at most `limit`. iceoryx2 0.10 can
/// wait forever while removing the resources of a process that was killed in the middle of
/// creating a shared-memory segment (a segment of size 0 is retried without a timeout); the
/// link must not hang with it. At most one such clean-up runs at a time: while one is still
/// under way, this returns at once.
pub fn cleanup_dead_nodes_bounded<S: Service>(limit: Duration) {
    use std::sync::atomic::{AtomicBool, Ordering};
    static RUNNING: AtomicBool = AtomicBool::new(false);
    if RUNNING.swap(true, Ordering::AcqRel) {
        return;
    }
    let (tx, rx) = std::sync::mpsc::channel();
    let spawned = std::thread::Builder::new()
        .name("cosim-iox2-cleanup".into())
        .spawn(move || {
            let n = cleanup_dead_nodes::<S>();
            RUNNING.store(false, Ordering::Release);
            let _ = tx.send(n);
        });
    match spawned {
        Ok(_) => {
            let _ = rx.recv_timeout(limit);
        }
        Err(_) => RUNNING.store(false, Ordering::Release),
    }
}

fn node_is_named<V: NodeView>(view: &V, name: &str) -> bool {
    view.details()
        .as_ref()
        .is_some_and(|d| d.name().as_str() == name)
}

/// Payloads this module moves: plain `#[repr(C)]` copies.
trait Wire: Debug + IceoryxSend + ZeroCopySend + Copy + 'static {}
impl<T: Debug + IceoryxSend + ZeroCopySend + Copy + 'static> Wire for T {}

fn setup_err(run: &str, what: String, reason: String) -> TransportError {
    TransportError::Setup {
        run: run.to_owned(),
        what,
        reason,
    }
}

fn service_name(run: &str, name: &str) -> Result<ServiceName, TransportError> {
    ServiceName::new(name).map_err(|e| setup_err(run, format!("service {name}"), format!("{e:?}")))
}

/// What a user can do about a failure to open or create a service of the run: another
/// program's service of the same name (different payload or settings), or one of another user.
fn open_hint(name: &str, e: &impl std::fmt::Debug, shown: String) -> String {
    let dbg = format!("{e:?}");
    if dbg.contains("Incompatible") || dbg.contains("DoesNotSupport") {
        format!(
            "{shown}: a service named {name} already exists with another payload type or other \
             settings, created by another program or another cosim version (this one speaks \
             wire protocol {}); stop the process that holds it, or give this run another run id",
            crate::msg::PROTOCOL_VERSION
        )
    } else if dbg.contains("InsufficientPermissions") {
        format!(
            "{shown}: {}",
            foreign_owner_hint().unwrap_or_else(|| {
                "permission denied on iceoryx2's files under its directory or /dev/shm: they \
                 belong to another user (cosim's services are owner-only); run cosim as that user"
                    .into()
            })
        )
    } else {
        shown
    }
}

/// When iceoryx2's directory belongs to another user than this process's: what to do.
fn foreign_owner_hint() -> Option<String> {
    use std::os::unix::fs::MetadataExt;
    let root = iox2_config().global.root_path().to_string();
    let owner = std::fs::metadata(&root).map(|m| m.uid()).ok();
    let me = std::fs::metadata("/proc/self").map(|m| m.uid()).ok();
    match (owner, me) {
        (Some(o), Some(m)) if o != m => Some(format!(
            "iceoryx2's directory {root} belongs to user {o}, and this process runs as user {m}; \
             cosim's shared-memory services are owner-only, so the runs of one machine must \
             all be started by one user. Run cosim as user {o}, or, when no run of that user is \
             active, have that user remove {root}"
        )),
        _ => None,
    }
}

/// Opens or creates a publish-subscribe service of the run with the protocol's QoS.
fn open_pubsub<S: Service, T: Wire>(
    node: &Node<S>,
    run: &str,
    name: &str,
) -> Result<PubSubFactory<S, T>, TransportError> {
    node.service_builder(&service_name(run, name)?)
        .publish_subscribe::<T>()
        .history_size(HISTORY_SIZE)
        .subscriber_max_buffer_size(SUBSCRIBER_BUFFER_SIZE)
        .enable_safe_overflow(true)
        .max_publishers(MAX_PUBLISHERS)
        .max_subscribers(MAX_SUBSCRIBERS)
        .max_nodes(MAX_NODES)
        .open_or_create()
        .map_err(|e| {
            setup_err(
                run,
                format!("service {name}"),
                open_hint(name, &e, e.to_string()),
            )
        })
}

/// Opens or creates an event service of the run with the protocol's limits.
fn open_event<S: Service>(
    node: &Node<S>,
    run: &str,
    name: &str,
) -> Result<EventFactory<S>, TransportError> {
    node.service_builder(&service_name(run, name)?)
        .event()
        .max_notifiers(MAX_EVENT_PORTS)
        .max_listeners(MAX_EVENT_PORTS)
        .max_nodes(MAX_NODES)
        .open_or_create()
        .map_err(|e| {
            setup_err(
                run,
                format!("service {name}"),
                open_hint(name, &e, e.to_string()),
            )
        })
}

/// One side of a run: a node, the publisher + notifier it writes with and the subscriber +
/// listener it reads with. Tx/Rx are the payload types sent and received.
struct Endpoint<S: Service, Tx: Wire, Rx: Wire> {
    // Ports first so that they are released before the node (fields drop in order).
    publisher: Publisher<S, Tx, ()>,
    notifier: Notifier<S>,
    subscriber: Subscriber<S, Rx, ()>,
    listener: Listener<S>,
    node: Node<S>,
    names: Iox2Names,
    role: Role,
    tx_service: String,
    rx_service: String,
    tx_event: String,
    rx_event: String,
    opts: Iox2Options,
    /// Unique id of the peer's node once it has been seen alive.
    peer_id: Option<UniqueNodeId>,
    /// Set when the peer was found dead or gone; reported once no message is left.
    peer_gone: Option<String>,
    /// When the peer's liveness was last looked up.
    last_liveness_check: Instant,
}

impl<S: Service, Tx: Wire, Rx: Wire> Endpoint<S, Tx, Rx> {
    fn open(run: &str, role: Role, opts: &Iox2Options) -> Result<Self, TransportError> {
        let names = Iox2Names::new(run)?;
        let config = iox2_config();
        let mut opts = opts.clone();
        opts.wait_slice = opts
            .wait_slice
            .clamp(Duration::from_millis(1), MAX_WAIT_SLICE);

        // A run id reused after a crash: remove what killed processes left behind before
        // opening the services (they may still count as participants otherwise).
        cleanup_dead_nodes_bounded::<S>(CLEANUP_WAIT);

        let setup = |what: String, reason: String| setup_err(run, what, reason);
        let node_name_str = names.node(role);
        let node_name = NodeName::new(node_name_str)
            .map_err(|e| setup(format!("node {node_name_str}"), format!("{e:?}")))?;
        let node = NodeBuilder::new()
            .name(&node_name)
            .config(config)
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<S>()
            .map_err(|e| {
                use iceoryx2::node::NodeCreationFailure as F;
                let reason = match e {
                    // iceoryx2 reports a directory of another user as an internal error.
                    F::InsufficientPermissions | F::InternalError => match foreign_owner_hint() {
                        Some(hint) => format!("{e}: {hint}"),
                        None => e.to_string(),
                    },
                    e => e.to_string(),
                };
                setup(format!("node {node_name_str}"), reason)
            })?;

        let (tx_service, rx_service, tx_event, rx_event) = match role {
            Role::Plant => (
                &names.state,
                &names.command,
                &names.state_event,
                &names.command_event,
            ),
            Role::Controller => (
                &names.command,
                &names.state,
                &names.command_event,
                &names.state_event,
            ),
        };

        let tx_pubsub = open_pubsub::<S, Tx>(&node, run, tx_service)?;
        let rx_pubsub = open_pubsub::<S, Rx>(&node, run, rx_service)?;
        let tx_ev = open_event(&node, run, tx_event)?;
        let rx_ev = open_event(&node, run, rx_event)?;

        let publisher = tx_pubsub.publisher_builder().create().map_err(|e| {
            use iceoryx2::port::publisher::PublisherCreateError;
            let reason = match e {
                PublisherCreateError::ExceedsMaxSupportedPublishers => format!(
                    "run {run} already has a {role} (another process publishes on \
                     {tx_service}); this one is refused and the run in progress goes on. \
                     Stop the other {role}, or give this one another run id"
                ),
                e => e.to_string(),
            };
            setup(format!("publisher on {tx_service}"), reason)
        })?;
        let subscriber = rx_pubsub
            .subscriber_builder()
            .create()
            .map_err(|e| setup(format!("subscriber on {rx_service}"), e.to_string()))?;
        let notifier = tx_ev
            .notifier_builder()
            .create()
            .map_err(|e| setup(format!("notifier on {tx_event}"), e.to_string()))?;
        let listener = rx_ev
            .listener_builder()
            .create()
            .map_err(|e| setup(format!("listener on {rx_event}"), e.to_string()))?;

        Ok(Self {
            publisher,
            notifier,
            subscriber,
            listener,
            node,
            tx_service: tx_service.clone(),
            rx_service: rx_service.clone(),
            tx_event: tx_event.clone(),
            rx_event: rx_event.clone(),
            names,
            role,
            opts,
            peer_id: None,
            peer_gone: None,
            last_liveness_check: Instant::now(),
        })
    }

    fn run(&self) -> String {
        self.names.run.clone()
    }

    fn io_err(&self, op: &'static str, service: &str, reason: String) -> TransportError {
        TransportError::Io {
            run: self.run(),
            op,
            service: service.to_owned(),
            reason,
        }
    }

    /// Publishes `msg`, then wakes the peer's listener.
    fn send(&self, msg: &Tx) -> Result<(), TransportError> {
        let sample = self
            .publisher
            .loan_uninit()
            .map_err(|e| self.io_err("send", &self.tx_service, format!("loan: {e}")))?;
        sample
            .write_payload(*msg)
            .send()
            .map_err(|e| self.io_err("send", &self.tx_service, e.to_string()))?;
        self.notifier.notify().map_err(|e| {
            self.io_err(
                "send",
                &self.tx_service,
                format!("notify on {}: {e}", self.tx_event),
            )
        })?;
        Ok(())
    }

    fn try_recv(&self) -> Result<Option<Rx>, TransportError> {
        match self.subscriber.receive() {
            Ok(Some(sample)) => Ok(Some(*sample)),
            Ok(None) => Ok(None),
            Err(e) => Err(self.io_err("receive", &self.rx_service, e.to_string())),
        }
    }

    fn listener_err(&self, what: &str, e: impl std::fmt::Display) -> TransportError {
        self.io_err(
            "receive",
            &self.rx_service,
            format!("{what} on {}: {e}", self.rx_event),
        )
    }

    /// Returns the next message, or `None` once `until` has passed, waiting as
    /// `opts.wait` says: spinning, spinning then blocking on the listener in slices, or
    /// blocking at once. A slice that ends without a message (or, when spinning, every
    /// `wait_slice`) may trigger a liveness check of the peer.
    fn wait_for(&mut self, until: Instant) -> Result<Option<Rx>, TransportError> {
        if Instant::now() >= until {
            // Already late (a real-time plant behind the clock): no spinning past the deadline.
            return self.give_up();
        }
        let spin_tries = match self.opts.wait {
            WaitStrategy::Spin => return self.spin_until(until),
            WaitStrategy::Hybrid => self.opts.spin_tries,
            WaitStrategy::Block => 0,
        };
        for i in 0..spin_tries {
            if let Some(m) = self.try_recv()? {
                return Ok(Some(m));
            }
            if i % HYBRID_CLOCK_EVERY == HYBRID_CLOCK_EVERY - 1 {
                // The spinning phase ends at the deadline too.
                if Instant::now() >= until {
                    return self.give_up();
                }
            }
            if i % HYBRID_YIELD_EVERY == HYBRID_YIELD_EVERY - 1 {
                std::thread::yield_now();
            } else {
                std::hint::spin_loop();
            }
        }
        self.block_until(until)
    }

    /// [`WaitStrategy::Spin`]: polls until a message arrives or `until` passes, never
    /// sleeping; every [`SPIN_YIELD_EVERY`] attempts it yields, looks at the clock and, once
    /// per `wait_slice`, checks that the peer is alive.
    fn spin_until(&mut self, until: Instant) -> Result<Option<Rx>, TransportError> {
        loop {
            for _ in 0..SPIN_YIELD_EVERY {
                if let Some(m) = self.try_recv()? {
                    return Ok(Some(m));
                }
                std::hint::spin_loop();
            }
            std::thread::yield_now();
            if super::stop_requested() {
                return Err(TransportError::Interrupted { run: self.run() });
            }
            if let Some(detail) = &self.peer_gone {
                // A message sent just before the peer left is still delivered first.
                if let Some(m) = self.try_recv()? {
                    return Ok(Some(m));
                }
                return Err(TransportError::PeerGone {
                    run: self.run(),
                    peer: self.role.peer(),
                    detail: detail.clone(),
                });
            }
            let now = Instant::now();
            if now >= until {
                return self.give_up();
            }
            if now.duration_since(self.last_liveness_check) >= self.opts.wait_slice {
                self.check_peer();
            }
        }
    }

    /// Polls without blocking until a message arrives or `until` passes; used for the tail of
    /// a wait shorter than [`MIN_BLOCKING_WAIT`].
    fn poll_until(&mut self, until: Instant) -> Result<Option<Rx>, TransportError> {
        loop {
            for _ in 0..HYBRID_YIELD_EVERY {
                if let Some(m) = self.try_recv()? {
                    return Ok(Some(m));
                }
                std::hint::spin_loop();
            }
            if Instant::now() >= until {
                return self.give_up();
            }
            std::thread::yield_now();
        }
    }

    /// The end of a wait whose deadline passed: a last look for a message, and the peer's
    /// liveness check if one is due, so that a receiver that is always late (a real-time plant
    /// behind the clock) still notices a dead peer within a wait slice.
    fn give_up(&mut self) -> Result<Option<Rx>, TransportError> {
        if let Some(m) = self.try_recv()? {
            return Ok(Some(m));
        }
        if self.peer_gone.is_none() && self.last_liveness_check.elapsed() >= self.opts.wait_slice {
            self.check_peer();
        }
        Ok(None)
    }

    /// Blocks on the listener in slices of at most `wait_slice` until a message arrives or
    /// `until` passes. A slice is never shorter than [`MIN_BLOCKING_WAIT`]; a stop request
    /// ([`super::STOP`]) ends the wait within one slice.
    fn block_until(&mut self, until: Instant) -> Result<Option<Rx>, TransportError> {
        loop {
            // Forget wake-ups of messages already taken while spinning, then look once more:
            // anything published after this look notifies the wait below.
            self.listener
                .try_wait(|_| {})
                .map_err(|e| self.listener_err("try_wait", e))?;
            if let Some(m) = self.try_recv()? {
                return Ok(Some(m));
            }
            if let Some(detail) = &self.peer_gone {
                return Err(TransportError::PeerGone {
                    run: self.run(),
                    peer: self.role.peer(),
                    detail: detail.clone(),
                });
            }
            if super::stop_requested() {
                return Err(TransportError::Interrupted { run: self.run() });
            }
            let now = Instant::now();
            if now >= until {
                return self.give_up();
            }
            let slice = (until - now).min(self.opts.wait_slice);
            if slice < MIN_BLOCKING_WAIT {
                // Too short to block on: iceoryx2 turns a timeout below the socket timeout's
                // resolution into SO_RCVTIMEO {0, 0}, which waits forever. Poll out the rest.
                return self.poll_until(until);
            }
            match self.listener.timed_wait(|_| {}, slice) {
                Ok(_) => {}
                // A signal (e.g. SIGCHLD) cut the wait short; just go round again.
                Err(iceoryx2::port::listener::ListenerWaitError::InterruptSignal) => {}
                Err(e) => return Err(self.listener_err("timed_wait", e)),
            }
            if let Some(m) = self.try_recv()? {
                return Ok(Some(m));
            }
            if self.last_liveness_check.elapsed() >= self.opts.wait_slice {
                self.check_peer();
            }
        }
    }

    /// Looks the peer's node up in the node list. Records its id the first time it is seen
    /// alive; marks the peer gone if that node is dead or no longer listed, or if a node with
    /// the peer's name is dead and no live one exists. Dead peer nodes get their stale
    /// resources removed. A failing node list is inconclusive and changes nothing.
    fn check_peer(&mut self) {
        self.last_liveness_check = Instant::now();
        let peer_name = self.names.node(self.role.peer()).to_owned();
        let known = self.peer_id;
        let mut alive: Option<UniqueNodeId> = None;
        let mut dead: Vec<DeadNodeView<S>> = Vec::new();
        let listed = Node::<S>::list(self.node.config(), |state| {
            match state {
                NodeState::Alive(view)
                    if alive.is_none()
                        && node_is_named(&view, &peer_name)
                        && known.is_none_or(|id| id == *view.id()) =>
                {
                    alive = Some(*view.id());
                }
                NodeState::Dead(view) if node_is_named(&view, &peer_name) => dead.push(view),
                _ => {}
            }
            CallbackProgression::Continue
        });
        if listed.is_err() {
            return;
        }
        let known_dead = known.is_some_and(|id| dead.iter().any(|v| *v.id() == id));
        let any_dead = !dead.is_empty();
        // A dead peer node whose resources could not be removed stays listed; once reported,
        // it must not make every later link of this process report its peer gone again.
        let dead_ids: Vec<UniqueNodeId> = dead.iter().map(|v| *v.id()).collect();
        let new_dead = {
            let mut reported = REPORTED_DEAD.lock().unwrap_or_else(|e| e.into_inner());
            let fresh = dead_ids.iter().any(|id| !reported.contains(id));
            for id in dead_ids {
                if !reported.contains(&id) {
                    if reported.len() >= 64 {
                        reported.remove(0);
                    }
                    reported.push(id);
                }
            }
            fresh
        };
        drop(dead);
        if any_dead {
            // Another process may be cleaning it up concurrently; either way it is gone.
            cleanup_dead_nodes_bounded::<S>(CLEANUP_WAIT);
        }
        match (known, alive) {
            (Some(_), _) if known_dead => {
                self.peer_gone = Some(format!(
                    "node {peer_name} is dead (its process ended without cleaning up); \
                     its stale resources are removed"
                ));
            }
            (Some(_), None) => {
                self.peer_gone = Some(format!("node {peer_name} left the node list"));
            }
            (None, Some(id)) => self.peer_id = Some(id),
            (None, None) if new_dead => {
                self.peer_gone = Some(format!(
                    "node {peer_name} is dead (its process ended without cleaning up); \
                     its stale resources are removed"
                ));
            }
            _ => {}
        }
    }

    /// Waits for a message until `deadline`; `Timeout` names the peer and the time waited
    /// since `start` (`None`: since this call found nothing waiting). A message that is
    /// already there is returned without reading the clock.
    fn recv(&mut self, deadline: Instant, start: Option<Instant>) -> Result<Rx, TransportError> {
        if let Some(m) = self.try_recv()? {
            return Ok(m);
        }
        let start = start.unwrap_or_else(Instant::now);
        match self.wait_for(deadline)? {
            Some(m) => Ok(m),
            None => Err(self.timeout(start)),
        }
    }

    fn timeout(&self, start: Instant) -> TransportError {
        TransportError::Timeout {
            run: self.run(),
            peer: self.role.peer(),
            waited_ms: u64::try_from(start.elapsed().as_millis()).unwrap_or(u64::MAX),
        }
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
    /// `Hello` (or `Abort`) that carries `hello.run_token` and a non-zero controller token
    /// arrives, and returns its header; other commands (stale replies, foreign processes,
    /// copies of the Hello) are skipped.
    fn connect(&mut self, hello: &Header, deadline: Instant) -> Result<Header, TransportError> {
        let start = Instant::now();
        let announce = PlantState::zeroed(hello_header(hello));
        loop {
            self.ep.send(&announce)?;
            let next = (Instant::now() + self.ep.opts.hello_period).min(deadline);
            match self.ep.wait_for(next)? {
                // A controller's token is never 0: a command with token 0 is a copy of this
                // Hello's header, not a reply.
                Some(cmd)
                    if cmd.header.run_token == hello.run_token
                        && cmd.header.controller_token != 0
                        && (is_kind(&cmd.header, MsgKind::Hello)
                            || is_kind(&cmd.header, MsgKind::Abort)) =>
                {
                    self.ep.check_peer();
                    return Ok(cmd.header);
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
    /// Waits for a state of kind `Hello`, answers it with a command whose header is `hello`
    /// (kind forced to `Hello`, `run_token` set to the plant's) and returns the plant's header.
    /// A state of kind `Abort` is returned as is (not answered); other states are skipped.
    fn connect(&mut self, hello: &Header, deadline: Instant) -> Result<Header, TransportError> {
        let start = Instant::now();
        loop {
            let state = self.ep.recv(deadline, Some(start))?;
            if is_kind(&state.header, MsgKind::Hello) {
                let reply = JointCommand::zeroed(Header {
                    run_token: state.header.run_token,
                    ..hello_header(hello)
                });
                // Look the plant's node up before replying: until it has the reply, the plant
                // is still in its `connect`, so it is certainly listed now. (After the reply it
                // might already be gone, and a node never seen cannot be missed.)
                self.ep.check_peer();
                self.ep.send(&reply)?;
                self.hello_reply = Some(reply);
                return Ok(state.header);
            }
            if is_kind(&state.header, MsgKind::Abort) {
                return Ok(state.header);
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn run_id_rules() {
        assert!(validate_run_id("run_1-A").is_ok());
        assert!(validate_run_id(&"x".repeat(MAX_RUN_ID_LEN)).is_ok());
        for bad in ["", "a/b", "a b", "é", "a.b"] {
            assert!(matches!(
                validate_run_id(bad),
                Err(TransportError::InvalidRunId { .. })
            ));
        }
        assert!(validate_run_id(&"x".repeat(MAX_RUN_ID_LEN + 1)).is_err());
    }

    #[test]
    fn names_follow_the_protocol() {
        let n = Iox2Names::new("r1").unwrap();
        assert_eq!(n.state, "cosim/r1/state");
        assert_eq!(n.command, "cosim/r1/command");
        assert_eq!(n.state_event, "cosim/r1/state/event");
        assert_eq!(n.command_event, "cosim/r1/command/event");
        assert_eq!(n.node(Role::Plant), "cosim/r1/plant");
        assert_eq!(n.node(Role::Controller), "cosim/r1/controller");
    }

    #[test]
    fn wait_strategies_parse_and_print() {
        for w in WaitStrategy::ALL {
            assert_eq!(w.as_str().parse::<WaitStrategy>(), Ok(w));
            assert_eq!(w.to_string(), w.as_str());
        }
        assert_eq!(" SPIN ".parse::<WaitStrategy>(), Ok(WaitStrategy::Spin));
        assert!("poll".parse::<WaitStrategy>().is_err());
        assert_eq!(Iox2Options::default().wait, WaitStrategy::Hybrid);
        assert_eq!(
            Iox2Options::with_wait(WaitStrategy::Block).spin_tries,
            Iox2Options::default().spin_tries
        );
    }

    fn unit_run(tag: &str) -> String {
        use std::sync::atomic::{AtomicU32, Ordering};
        static COUNTER: AtomicU32 = AtomicU32::new(0);
        let n = COUNTER.fetch_add(1, Ordering::Relaxed);
        format!("u{}-{tag}-{n}", std::process::id())
    }

    fn unit_hello() -> Header {
        Header {
            protocol: crate::msg::PROTOCOL_VERSION,
            kind: MsgKind::Hello as u32,
            step: 0,
            dof: 3,
            task_dim: 2,
            dt_ns: 1_000_000,
            model_hash: 7,
            run_token: 0x5eed,
            controller_token: 0,
        }
    }

    /// A controller's Hello: its own non-zero token.
    fn unit_controller_hello() -> Header {
        Header {
            run_token: 0,
            controller_token: 0xc0de,
            ..unit_hello()
        }
    }

    /// Plant and controller threads over `local::Service`, each side waiting with `plant_wait`
    /// / `controller_wait`: every step is answered with τ₀ = 2 q₀, in order.
    fn lockstep_with(plant_wait: WaitStrategy, controller_wait: WaitStrategy, steps: u64) {
        use iceoryx2::prelude::local;
        let run = unit_run(plant_wait.as_str());
        let deadline = Instant::now() + Duration::from_secs(20);
        let controller = {
            let run = run.clone();
            std::thread::spawn(move || -> Result<u64, TransportError> {
                let opts = Iox2Options::with_wait(controller_wait);
                let mut link = Iox2ControllerLink::<local::Service>::open_with(&run, &opts)?;
                let hello = unit_controller_hello();
                link.connect(&hello, deadline)?;
                let mut answered = 0;
                loop {
                    let state = link.recv_state(deadline)?;
                    match state.header.msg_kind() {
                        Some(MsgKind::Step) => {
                            let mut cmd = JointCommand::zeroed(Header::with(
                                &hello,
                                MsgKind::Step,
                                state.header.step,
                            ));
                            cmd.tau[0] = 2.0 * state.q[0];
                            link.send_command(&cmd)?;
                            answered += 1;
                        }
                        Some(MsgKind::End) => return Ok(answered),
                        other => panic!("unexpected state kind {other:?}"),
                    }
                }
            })
        };
        let opts = Iox2Options::with_wait(plant_wait);
        let mut link = Iox2PlantLink::<local::Service>::open_with(&run, &opts).unwrap();
        let hello = unit_hello();
        link.connect(&hello, deadline).unwrap();
        for k in 0..steps {
            let mut state = PlantState::zeroed(Header::with(&hello, MsgKind::Step, k));
            state.q[0] = k as f64;
            link.send_state(&state).unwrap();
            let cmd = loop {
                let cmd = link.recv_command(deadline).unwrap();
                if cmd.header.msg_kind() == Some(MsgKind::Step) {
                    break cmd;
                }
            };
            assert_eq!(cmd.header.step, k);
            assert_eq!(cmd.tau[0], 2.0 * k as f64);
        }
        link.send_state(&PlantState::zeroed(Header::with(
            &hello,
            MsgKind::End,
            steps,
        )))
        .unwrap();
        assert_eq!(controller.join().unwrap().unwrap(), steps);
    }

    #[test]
    fn every_wait_strategy_keeps_lockstep() {
        for w in WaitStrategy::ALL {
            lockstep_with(w, w, 300);
        }
        // Mixed strategies on the two sides work together.
        lockstep_with(WaitStrategy::Spin, WaitStrategy::Block, 100);
        lockstep_with(WaitStrategy::Block, WaitStrategy::Spin, 100);
    }

    /// A spinning receiver still notices a peer that left, and still honours its deadline.
    #[test]
    fn spinning_receiver_detects_a_gone_peer_and_times_out() {
        use iceoryx2::prelude::local;
        let opts = Iox2Options {
            wait_slice: Duration::from_millis(5),
            ..Iox2Options::with_wait(WaitStrategy::Spin)
        };
        // Timeout with no peer at all.
        let run = unit_run("spin-timeout");
        let mut plant = Iox2PlantLink::<local::Service>::open_with(&run, &opts).unwrap();
        let t0 = Instant::now();
        let e = plant
            .recv_command(t0 + Duration::from_millis(30))
            .unwrap_err();
        assert!(matches!(e, TransportError::Timeout { .. }), "{e}");
        assert!(t0.elapsed() >= Duration::from_millis(30));

        // A controller that connects, then closes its link.
        let run = unit_run("spin-gone");
        let deadline = Instant::now() + Duration::from_secs(20);
        let (connected, plant_connected) = std::sync::mpsc::channel::<()>();
        let controller = {
            let run = run.clone();
            std::thread::spawn(move || {
                let mut link = Iox2ControllerLink::<local::Service>::open(&run).unwrap();
                link.connect(&unit_controller_hello(), deadline).unwrap();
                // Leave only once the plant has seen this node alive (a node never seen cannot
                // be missed).
                plant_connected.recv().unwrap();
            })
        };
        let mut plant = Iox2PlantLink::<local::Service>::open_with(&run, &opts).unwrap();
        plant.connect(&unit_hello(), deadline).unwrap();
        connected.send(()).unwrap();
        controller.join().unwrap();
        let t0 = Instant::now();
        let e = plant.recv_command(deadline).unwrap_err();
        assert!(matches!(e, TransportError::PeerGone { .. }), "{e}");
        assert!(t0.elapsed() < Duration::from_secs(5), "{:?}", t0.elapsed());
    }

    #[test]
    fn log_levels_parse() {
        assert_eq!(parse_log_level("WARN"), Some(LogLevel::Warn));
        assert_eq!(parse_log_level(" trace "), Some(LogLevel::Trace));
        assert_eq!(parse_log_level("loud"), None);
    }
}
