//! One side's ports of a run (publisher and notifier out, subscriber and listener in), what
//! [`crate::transport::port`]'s waiting needs of them ([`Port`]): a blocking wait on the
//! listener, and the peer looked up in the node list.

use super::setup::*;
use super::*;
use crate::transport::port::{Port, Tuning};

/// One side of a run: a node, the publisher + notifier it writes with and the subscriber +
/// listener it reads with. Tx/Rx are the payload types sent and received.
pub(super) struct Endpoint<S: Service, Tx: Wire, Rx: Wire> {
    // Ports first so that they are released before the node (fields drop in order).
    publisher: Publisher<S, Tx, ()>,
    notifier: Notifier<S>,
    subscriber: Subscriber<S, Rx, ()>,
    listener: Listener<S>,
    node: Node<S>,
    pub(super) names: Iox2Names,
    role: Role,
    tx_service: String,
    rx_service: String,
    tx_event: String,
    rx_event: String,
    pub(super) opts: Tuning,
    /// Unique id of the peer's node once it has been seen alive.
    peer_id: Option<UniqueNodeId>,
    /// Set when the peer was found dead or gone; reported once no message is left.
    peer_gone: Option<String>,
    /// When the peer's liveness was last looked up.
    last_liveness_check: Instant,
    /// The peer's process as the node list last showed it alive: its id and start time.
    peer_process: Option<(i32, u64)>,
    /// When the node list was last read, and how long until it is read again while the
    /// peer's process runs (see [`Endpoint::check_peer`]).
    last_full_check: Instant,
    full_check_every: Duration,
}

/// Shortest time between two readings of the node list while the peer's process is seen
/// running.
pub(super) const FULL_CHECK_PERIOD: Duration = Duration::from_secs(1);

/// Longest time between two readings of the node list, however long the last one took.
pub(super) const FULL_CHECK_MAX_PERIOD: Duration = Duration::from_secs(5);

/// A reading of the node list is repeated no sooner than this many times its own duration
/// later, so that it never takes more than a small share of a CPU, however many nodes there
/// are.
const FULL_CHECK_COST_FACTOR: u32 = 200;

/// Whether process `pid`, as this process sees it, runs `executable` (the file name iceoryx2
/// records for a node's process): the file name of `/proc/<pid>/exe`, or where that link
/// cannot be read (another user's process), the command name, which is its first 15 bytes. A
/// node of a process in another PID namespace carries an id that here may name an unrelated
/// process; this tells them apart.
pub(super) fn runs_executable(pid: i32, executable: &str) -> bool {
    if let Ok(target) = std::fs::read_link(format!("/proc/{pid}/exe")) {
        return target
            .file_name()
            .is_some_and(|n| n.to_string_lossy() == executable);
    }
    std::fs::read_to_string(format!("/proc/{pid}/comm")).is_ok_and(|c| {
        let c = c.trim_end_matches('\n');
        !c.is_empty() && executable.starts_with(c) && (c.len() == executable.len() || c.len() == 15)
    })
}

/// Start time of process `pid` (field 22 of `/proc/<pid>/stat`, clock ticks since boot), which
/// a later process that reuses the id does not share; `None` when no such process is visible
/// or it has ended (a zombie not yet reaped).
pub(super) fn process_start_time(pid: i32) -> Option<u64> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    // The command name (field 2) is in parentheses and may hold spaces: count after it.
    let (_, rest) = stat.rsplit_once(')')?;
    let mut fields = rest.split_whitespace();
    if matches!(fields.next(), Some("Z" | "X" | "x")) {
        return None;
    }
    fields.nth(18)?.parse().ok()
}

impl<S: Service, Tx: Wire, Rx: Wire> Endpoint<S, Tx, Rx> {
    pub(super) fn open(run: &str, role: Role, opts: &Tuning) -> Result<Self, TransportError> {
        let names = Iox2Names::new(run)?;
        let config = iox2_config();
        let opts = opts.clone().clamped();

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

        // The one publisher slot may still be held by a killed process of this role whose
        // resources are being removed: by another process of the run opening at the same
        // time, or by a clean-up slower than `CLEANUP_WAIT`. Retry while such a dead node is
        // listed; a live holder is refused at once.
        let slot_deadline = Instant::now() + DEAD_SLOT_WAIT;
        let publisher = loop {
            use iceoryx2::port::publisher::PublisherCreateError;
            match tx_pubsub.publisher_builder().create() {
                Ok(p) => break p,
                Err(PublisherCreateError::ExceedsMaxSupportedPublishers)
                    if Instant::now() < slot_deadline && dead_node_may_hold::<S>(node_name_str) =>
                {
                    cleanup_dead_nodes_bounded::<S>(CLEANUP_WAIT);
                    std::thread::sleep(Duration::from_millis(10));
                }
                Err(e) => {
                    let reason = match e {
                        PublisherCreateError::ExceedsMaxSupportedPublishers => format!(
                            "run {run} already has a {role} (another process publishes on \
                             {tx_service}); this one is refused and the run in progress goes \
                             on. Stop the other {role}, or give this one another run id"
                        ),
                        e => e.to_string(),
                    };
                    return Err(setup(format!("publisher on {tx_service}"), reason));
                }
            }
        };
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
            peer_process: None,
            last_full_check: Instant::now(),
            full_check_every: FULL_CHECK_PERIOD,
        })
    }

    pub(super) fn run(&self) -> String {
        self.names.run.clone()
    }

    pub(super) fn io_err(&self, op: &'static str, service: &str, reason: String) -> TransportError {
        TransportError::Io {
            run: self.run(),
            op,
            service: service.to_owned(),
            reason,
        }
    }

    /// Publishes `msg`, then wakes the peer's listener.
    pub(super) fn send(&self, msg: &Tx) -> Result<(), TransportError> {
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

    pub(super) fn try_recv(&self) -> Result<Option<Rx>, TransportError> {
        match self.subscriber.receive() {
            Ok(Some(sample)) => Ok(Some(*sample)),
            Ok(None) => Ok(None),
            Err(e) => Err(self.io_err("receive", &self.rx_service, e.to_string())),
        }
    }

    pub(super) fn listener_err(&self, what: &str, e: impl std::fmt::Display) -> TransportError {
        self.io_err(
            "receive",
            &self.rx_service,
            format!("{what} on {}: {e}", self.rx_event),
        )
    }

    fn forget(&mut self) {
        self.peer_id = None;
        self.peer_gone = None;
        self.peer_process = None;
    }

    /// Looks the peer's node up in the node list. Records its id the first time it is seen
    /// alive; marks the peer gone if that node is dead or no longer listed, or if a node with
    /// the peer's name is dead and no live one exists. Dead peer nodes get their stale
    /// resources removed. A failing node list is inconclusive and changes nothing.
    ///
    /// Reading the node list costs a file read and a parse per node of the machine, so while
    /// the peer's process (id and start time, from the last reading) still runs, the list is
    /// read again only every [`FULL_CHECK_COST_FACTOR`] times the last reading's duration,
    /// within [`FULL_CHECK_PERIOD`]..=[`FULL_CHECK_MAX_PERIOD`]: a process that died is
    /// noticed at the next check, one that left the run without exiting within that period.
    pub(super) fn check_peer(&mut self) {
        self.last_liveness_check = Instant::now();
        if let (Some(_), Some((pid, start))) = (self.peer_id, self.peer_process) {
            if self.last_full_check.elapsed() < self.full_check_every
                && process_start_time(pid) == Some(start)
            {
                return;
            }
        }
        let reading = Instant::now();
        let peer_name = self.names.node(self.role.peer()).to_owned();
        let known = self.peer_id;
        let mut alive: Option<UniqueNodeId> = None;
        let mut alive_pid: Option<i32> = None;
        // Live nodes under the peer's name that could be the peer: more than one while a
        // controller that handed over is still leaving and its successor has arrived.
        let mut candidates = 0usize;
        let mut dead: Vec<DeadNodeView<S>> = Vec::new();
        let listed = Node::<S>::list(self.node.config(), |state| {
            match state {
                NodeState::Alive(view)
                    if node_is_named(&view, &peer_name)
                        && known.is_none_or(|id| id == *view.id()) =>
                {
                    candidates += 1;
                    if alive.is_some() {
                        return CallbackProgression::Continue;
                    }
                    alive = Some(*view.id());
                    alive_pid = view.details().as_ref().and_then(|d| {
                        let pid = d.process_id().value();
                        runs_executable(pid, &d.executable().to_string()).then_some(pid)
                    });
                }
                NodeState::Dead(view) if node_is_named(&view, &peer_name) => dead.push(view),
                _ => {}
            }
            CallbackProgression::Continue
        });
        if listed.is_err() {
            return;
        }
        self.last_full_check = Instant::now();
        self.full_check_every = (reading.elapsed() * FULL_CHECK_COST_FACTOR)
            .clamp(FULL_CHECK_PERIOD, FULL_CHECK_MAX_PERIOD);
        // Seen alive: its process stands for it until the next reading. A process that cannot
        // be matched to the node's executable (another PID namespace) leaves every check to
        // the node list.
        self.peer_process = alive_pid.and_then(|pid| Some((pid, process_start_time(pid)?)));
        if known.is_none() && candidates > 1 {
            // Which of them sent the Hello cannot be told from the list: bind none yet, and
            // look again at the next check (the one leaving will be gone by then). Binding
            // the leaving one would report the new peer gone when the old one's node goes.
            self.peer_process = None;
            alive = None;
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
}

impl<S: Service, Tx: Wire, Rx: Wire> Port for Endpoint<S, Tx, Rx> {
    type Tx = Tx;
    type Rx = Rx;

    fn send(&mut self, msg: &Tx) -> Result<(), TransportError> {
        Endpoint::send(self, msg)
    }

    fn try_recv(&mut self) -> Result<Option<Rx>, TransportError> {
        Endpoint::try_recv(self)
    }

    /// Blocks on the listener. No draining of wake-ups before: a wake-up left by a message
    /// already taken (while spinning, or in the round before) only ends this wait at once,
    /// and the caller comes round to block again. Draining first would cost two more system
    /// calls on every receive of `Block`, where no such wake-up is left.
    fn block(&mut self, slice: Duration) -> Result<Option<Rx>, TransportError> {
        match self.listener.timed_wait(|_| {}, slice) {
            Ok(_) => Ok(None),
            // A signal (e.g. SIGCHLD) cut the wait short; the caller goes round again.
            Err(iceoryx2::port::listener::ListenerWaitError::InterruptSignal) => Ok(None),
            Err(e) => Err(self.listener_err("timed_wait", e)),
        }
    }

    fn check_peer(&mut self) {
        Endpoint::check_peer(self);
    }

    /// The next controller (or plant) under the node name is a new peer.
    fn forget_peer(&mut self) {
        self.forget();
    }

    fn peer_gone(&self) -> Option<&str> {
        self.peer_gone.as_deref()
    }

    fn last_liveness_check(&self) -> Instant {
        self.last_liveness_check
    }

    fn run(&self) -> &str {
        &self.names.run
    }

    fn role(&self) -> Role {
        self.role
    }

    fn tuning(&self) -> &Tuning {
        &self.opts
    }
}
