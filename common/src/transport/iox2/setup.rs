//! Setting iceoryx2 up for cosim: its configuration (no file looked up, quiet unless asked),
//! the bounded clean-up of dead nodes' resources, and opening the run's services with hints
//! that name the likely cause when that fails.

use super::*;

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

pub(super) fn parse_log_level(v: &str) -> Option<LogLevel> {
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
pub(super) static REPORTED_DEAD: std::sync::Mutex<Vec<UniqueNodeId>> =
    std::sync::Mutex::new(Vec::new());

/// Longest a link waits for the clean-up of dead nodes before it goes on without it.
pub const CLEANUP_WAIT: Duration = Duration::from_millis(200);

/// [`cleanup_dead_nodes`] on a helper thread, waited for at most `limit`. iceoryx2 0.10 can
/// wait forever while removing the resources of a process that was killed in the middle of
/// creating a shared-memory segment (a segment of size 0 is retried without a timeout); the
/// link must not hang with it. At most one such clean-up runs at a time: while one is still
/// under way (another link of this process opening), this waits for it, again at most
/// `limit`, so that an open never runs ahead of the removal of a dead peer's port.
pub fn cleanup_dead_nodes_bounded<S: Service>(limit: Duration) {
    use std::sync::atomic::{AtomicBool, Ordering};
    static RUNNING: AtomicBool = AtomicBool::new(false);
    if RUNNING.swap(true, Ordering::AcqRel) {
        // Another thread's clean-up is under way: wait for it (as long as for one's own), so
        // that an open that follows does not find what it removes still in place.
        let until = Instant::now() + limit;
        while RUNNING.load(Ordering::Acquire) && Instant::now() < until {
            std::thread::sleep(Duration::from_millis(1));
        }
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

/// Longest an open retries its publisher while a dead node of its own name (or one whose state
/// cannot be read) is listed and may still hold the slot: another process of the run may be
/// removing that node's resources at the same time, and iceoryx2 lets only one do it.
pub const DEAD_SLOT_WAIT: Duration = Duration::from_secs(2);

/// Whether a node that may hold a port of a node named `name` is not alive: listed dead under
/// that name, or in a state that does not say (being removed by another process, or not
/// readable). A listing that fails says nothing either, so it counts too.
pub(super) fn dead_node_may_hold<S: Service>(name: &str) -> bool {
    let mut found = false;
    let listed = Node::<S>::list(iox2_config(), |state| {
        found = match &state {
            NodeState::Dead(view) => node_is_named(view, name),
            NodeState::Inaccessible(_) | NodeState::Undefined(_) => true,
            NodeState::Alive(_) => false,
        };
        if found {
            CallbackProgression::Stop
        } else {
            CallbackProgression::Continue
        }
    });
    found || listed.is_err()
}

pub(super) fn node_is_named<V: NodeView>(view: &V, name: &str) -> bool {
    view.details()
        .as_ref()
        .is_some_and(|d| d.name().as_str() == name)
}

/// Payloads this module moves: plain `#[repr(C)]` copies.
pub(super) trait Wire: Debug + IceoryxSend + ZeroCopySend + Copy + 'static {}
impl<T: Debug + IceoryxSend + ZeroCopySend + Copy + 'static> Wire for T {}

pub(super) fn setup_err(run: &str, what: String, reason: String) -> TransportError {
    TransportError::Setup {
        run: run.to_owned(),
        what,
        reason,
    }
}

pub(super) fn service_name(run: &str, name: &str) -> Result<ServiceName, TransportError> {
    ServiceName::new(name).map_err(|e| setup_err(run, format!("service {name}"), format!("{e:?}")))
}

/// What a user can do about a failure to open or create a service of the run: another
/// program's service of the same name (different payload or settings), or one of another user.
pub(super) fn open_hint(name: &str, e: &impl std::fmt::Debug, shown: String) -> String {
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
pub(super) fn foreign_owner_hint() -> Option<String> {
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
pub(super) fn open_pubsub<S: Service, T: Wire>(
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
pub(super) fn open_event<S: Service>(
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
