//! How the plant and the controller exchange messages.
//!
//! The plant and controller loops are written against the two small traits [`PlantLink`] and
//! [`ControllerLink`]. [`iox2`] implements them over iceoryx2 publish/subscribe services (between
//! processes with `ipc::Service`, between threads with `local::Service`), `zenoh` over Zenoh
//! between hosts (cargo feature `zenoh`); both wait and shake hands with [`port`]'s code. The
//! in-process lockstep used by determinism tests implements [`PlantLink`] by calling the
//! controller directly.
//!
//! Processes open their link through one factory, [`open_plant_link`] and
//! [`open_controller_link`], by [`TransportKind`]: a new transport is one new module here, one
//! variant of [`TransportKind`] and one arm in each factory function. Command lines parse the
//! kind with its `FromStr`, so they learn its name without an edit.
//!
//! Links move messages and detect dead peers; they do not judge content. The handshake check
//! (protocol, dof, dt, model hash) and the step bookkeeping live in the plant and controller
//! loops, so every link behaves the same.

pub mod args;
pub mod iox2;
pub mod port;
#[cfg(feature = "zenoh")]
pub mod zenoh;

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use crate::msg::{JointCommand, PlantState};
use crate::wait::WaitStrategy;

/// Set by a process's SIGINT/SIGTERM handler. Every blocking wait of a link ends within one
/// wait slice with [`TransportError::Interrupted`] once it is set, whatever the waiting
/// strategy, so a stop request is never stuck behind a silent peer.
pub static STOP: AtomicBool = AtomicBool::new(false);

/// Makes SIGINT and SIGTERM set [`STOP`], in the plant's, the controller's and the launcher's
/// process alike: the plant stops at its next step with its outputs flushed, a controller ends
/// its wait for the next state within one wait slice and tells the plant with an `Abort`. A
/// second installation (tests, embedding) is not an error worth reporting.
pub fn install_stop_handler() {
    let _ = ctrlc::set_handler(|| STOP.store(true, Ordering::Relaxed));
}

/// Whether [`STOP`] has been set.
pub fn stop_requested() -> bool {
    STOP.load(Ordering::Relaxed)
}

/// How long a side connecting to its peer waits before it says what it waits for
/// ([`connect_with_notice`]).
pub const WAIT_NOTICE_AFTER: std::time::Duration = std::time::Duration::from_secs(1);

/// Connects with `connect` (given the deadline of the attempt) until `deadline`; when the
/// peer has not answered within [`WAIT_NOTICE_AFTER`], calls `notice` once and goes on
/// waiting. A timeout reports the whole wait.
pub fn connect_with_notice<T>(
    deadline: Instant,
    mut connect: impl FnMut(Instant) -> Result<T, TransportError>,
    notice: impl FnOnce(),
) -> Result<T, TransportError> {
    let start = Instant::now();
    let first = (start + WAIT_NOTICE_AFTER).min(deadline);
    match connect(first) {
        Err(TransportError::Timeout { .. }) if first < deadline => {
            notice();
            connect(deadline).map_err(|e| match e {
                TransportError::Timeout { run, peer, .. } => TransportError::Timeout {
                    run,
                    peer,
                    waited_ms: u64::try_from(start.elapsed().as_millis()).unwrap_or(u64::MAX),
                },
                e => e,
            })
        }
        other => other,
    }
}

/// Longest accepted run id, in bytes.
pub const MAX_RUN_ID_LEN: usize = 64;

/// Checks that `run` is a run id every transport accepts (it names services, nodes and
/// topics): 1 to [`MAX_RUN_ID_LEN`] characters out of `A-Z a-z 0-9 _ -`.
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

/// Which side of a run a process plays.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Role {
    /// The process integrating the dynamics.
    Plant,
    /// The process computing torques.
    Controller,
}

impl Role {
    /// Lower-case name used in service and node names and in messages.
    pub fn as_str(self) -> &'static str {
        match self {
            Role::Plant => "plant",
            Role::Controller => "controller",
        }
    }

    /// The other side.
    pub fn peer(self) -> Role {
        match self {
            Role::Plant => Role::Controller,
            Role::Controller => Role::Plant,
        }
    }
}

impl std::fmt::Display for Role {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// Failure of a link.
#[derive(Debug, thiserror::Error)]
pub enum TransportError {
    /// A run id that cannot be used in a service name.
    #[error("invalid run id {run:?}: {reason}")]
    InvalidRunId {
        /// The offending run id.
        run: String,
        /// Which rule it breaks.
        reason: String,
    },
    /// Creating a node, service, port or waitset failed.
    #[error("run {run}: cannot set up {what}: {reason}")]
    Setup {
        /// Run id.
        run: String,
        /// The iceoryx2 object (e.g. the service name).
        what: String,
        /// The underlying error, rendered.
        reason: String,
    },
    /// Nothing arrived from the peer before the deadline.
    #[error("run {run}: no message from the {peer} within {waited_ms} ms")]
    Timeout {
        /// Run id.
        run: String,
        /// The side that stayed silent.
        peer: Role,
        /// How long was waited, ms.
        waited_ms: u64,
    },
    /// The peer process died or left the run.
    #[error("run {run}: the {peer} process is gone ({detail})")]
    PeerGone {
        /// Run id.
        run: String,
        /// The side that vanished.
        peer: Role,
        /// How it was detected.
        detail: String,
    },
    /// A stop was requested (SIGINT/SIGTERM) while waiting for the peer.
    #[error("run {run}: stopped by a signal while waiting for the peer")]
    Interrupted {
        /// Run id.
        run: String,
    },
    /// Sending or receiving a sample failed.
    #[error("run {run}: {op} on {service} failed: {reason}")]
    Io {
        /// Run id.
        run: String,
        /// `send` or `receive`.
        op: &'static str,
        /// Service name.
        service: String,
        /// The underlying error, rendered.
        reason: String,
    },
}

/// The plant's end of a link.
pub trait PlantLink {
    /// Announces `hello` (kind `Hello`) until a controller answers with its own `Hello` (or
    /// `Abort`) carrying `hello.header.run_token`, or until `deadline`; returns the
    /// controller's message. Retries cover a controller that starts later than the plant.
    fn connect(
        &mut self,
        hello: &PlantState,
        deadline: Instant,
    ) -> Result<JointCommand, TransportError>;
    /// Publishes a state (kind `Step`, `End` or `Abort`).
    fn send_state(&mut self, state: &PlantState) -> Result<(), TransportError>;
    /// Returns the next command that arrives, waiting until `deadline`. Does not filter by
    /// kind or step: the caller validates.
    fn recv_command(&mut self, deadline: Instant) -> Result<JointCommand, TransportError>;
    /// After [`PlantLink::recv_command`] reported the bound controller gone
    /// ([`TransportError::PeerGone`]), makes this link ready to bind the next controller that
    /// answers and returns `true`; returns `false` where only a fresh link can be, and the
    /// caller then closes this one and opens another. iceoryx2 answers `false`: opening anew
    /// cleans up the dead node's ports. Zenoh answers `true`: its session outlives any one
    /// peer, and closing it would wait on a socket to the host that fell silent.
    fn ready_for_next_controller(&mut self) -> bool;
    /// The plant took a controller's `Hello` outside [`PlantLink::connect`] (after a loss or
    /// at a hand-over): the link stops watching the controller it watched before, and watches
    /// the one now there (bound once it is the only one). Without this, the earlier
    /// controller's end, seen later, would be reported as the new one's.
    fn controller_taken_back(&mut self);
}

/// The controller's end of a link.
pub trait ControllerLink {
    /// Waits for the plant's `Hello` until `deadline`, answers it with `hello` (its `run_token`
    /// replaced by the plant's), and returns the plant's message.
    fn connect(
        &mut self,
        hello: &JointCommand,
        deadline: Instant,
    ) -> Result<PlantState, TransportError>;
    /// Returns the next state that arrives, waiting until `deadline`. Repeated `Hello`s of the
    /// plant answered in `connect` (same run token) are answered again and skipped; anything
    /// else is returned for the caller to judge.
    fn recv_state(&mut self, deadline: Instant) -> Result<PlantState, TransportError>;
    /// Publishes a command (kind `Step` or `Abort`).
    fn send_command(&mut self, cmd: &JointCommand) -> Result<(), TransportError>;
}

/// The transports between two processes that a plant or a controller can be started with.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum TransportKind {
    /// iceoryx2 shared memory on one host ([`iox2`], `ipc::Service`).
    #[default]
    Iceoryx2,
    /// Zenoh over the network, plant and controller on different hosts (`zenoh`, built with
    /// the cargo feature of that name).
    Zenoh,
}

impl TransportKind {
    /// Every transport, in the order of the help texts.
    pub const ALL: [TransportKind; 2] = [Self::Iceoryx2, Self::Zenoh];

    /// Lower-case name, as a command-line value.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Iceoryx2 => "iceoryx2",
            Self::Zenoh => "zenoh",
        }
    }

    /// Whether this build has it (Zenoh is a cargo feature).
    pub fn built_in(self) -> bool {
        match self {
            Self::Iceoryx2 => true,
            Self::Zenoh => cfg!(feature = "zenoh"),
        }
    }
}

impl std::fmt::Display for TransportKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

impl std::str::FromStr for TransportKind {
    type Err = String;

    /// Parses a transport's name (case-insensitive; `ipc` for the default shared-memory one,
    /// as the launcher's `--transport` says); the error lists the known ones. `in-process`
    /// gets an error of its own: it is the launcher's one-process run, not a transport
    /// between processes.
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        if matches!(
            s.trim().to_ascii_lowercase().as_str(),
            "in-process" | "inprocess"
        ) {
            return Err(format!(
                "transport {:?} runs plant and controller in one process, a choice of the \
                 launcher (cosim run --transport in-process); between processes use {}",
                s.trim(),
                Self::ALL.map(Self::as_str).join(" or ")
            ));
        }
        crate::named::parse_named_or_alias(
            s,
            "transport",
            &Self::ALL,
            Self::as_str,
            &[("ipc", TransportKind::Iceoryx2)],
        )
    }
}

/// What every transport's link is told besides the run id.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct LinkOptions {
    /// How the link waits for the peer's next message.
    pub wait: WaitStrategy,
    /// Where a Zenoh link finds its peer (ignored by the other transports).
    pub zenoh: ZenohOptions,
}

/// How a Zenoh link reaches its peer.
///
/// With neither endpoints nor a file, the session is a Zenoh peer that finds the other side by
/// multicast scouting on the local network. With endpoints, it listens and connects where told
/// and scouts no further; a `connect` endpoint that is not up yet is retried until it is. A
/// configuration file is Zenoh's own (json5 or yaml), for routers, TLS or anything else;
/// `listen` and `connect` are applied on top of it.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct ZenohOptions {
    /// Endpoints to listen on, e.g. `tcp/127.0.0.1:7447`.
    pub listen: Vec<String>,
    /// Endpoints to connect to: the peer's listening endpoint, or a router's.
    pub connect: Vec<String>,
    /// A Zenoh configuration file.
    pub config: Option<std::path::PathBuf>,
}

/// The error of a transport this build does not have.
#[cfg(not(feature = "zenoh"))]
fn not_built(kind: TransportKind, run_id: &str) -> TransportError {
    TransportError::Setup {
        run: run_id.to_owned(),
        what: format!("the {kind} transport"),
        reason: format!(
            "this cosim was built without it; build with the cargo feature `{kind}` (on by \
             default: `cargo build --release`)"
        ),
    }
}

/// Opens the plant's end of run `run_id` over `kind`.
pub fn open_plant_link(
    kind: TransportKind,
    run_id: &str,
    opts: &LinkOptions,
) -> Result<Box<dyn PlantLink>, TransportError> {
    let tuning = port::Tuning::with_wait(opts.wait);
    Ok(match kind {
        TransportKind::Iceoryx2 => Box::new(
            iox2::Iox2PlantLink::<iceoryx2::prelude::ipc::Service>::open_with(run_id, &tuning)?,
        ),
        #[cfg(feature = "zenoh")]
        TransportKind::Zenoh => {
            Box::new(zenoh::ZenohPlantLink::open(run_id, &tuning, &opts.zenoh)?)
        }
        #[cfg(not(feature = "zenoh"))]
        TransportKind::Zenoh => return Err(not_built(kind, run_id)),
    })
}

/// Opens the controller's end of run `run_id` over `kind`.
pub fn open_controller_link(
    kind: TransportKind,
    run_id: &str,
    opts: &LinkOptions,
) -> Result<Box<dyn ControllerLink>, TransportError> {
    let tuning = port::Tuning::with_wait(opts.wait);
    Ok(match kind {
        TransportKind::Iceoryx2 => Box::new(iox2::Iox2ControllerLink::<
            iceoryx2::prelude::ipc::Service,
        >::open_with(run_id, &tuning)?),
        #[cfg(feature = "zenoh")]
        TransportKind::Zenoh => Box::new(zenoh::ZenohControllerLink::open(
            run_id,
            &tuning,
            &opts.zenoh,
        )?),
        #[cfg(not(feature = "zenoh"))]
        TransportKind::Zenoh => return Err(not_built(kind, run_id)),
    })
}

impl<L: PlantLink + ?Sized> PlantLink for Box<L> {
    fn connect(
        &mut self,
        hello: &PlantState,
        deadline: Instant,
    ) -> Result<JointCommand, TransportError> {
        (**self).connect(hello, deadline)
    }
    fn send_state(&mut self, state: &PlantState) -> Result<(), TransportError> {
        (**self).send_state(state)
    }
    fn recv_command(&mut self, deadline: Instant) -> Result<JointCommand, TransportError> {
        (**self).recv_command(deadline)
    }
    fn ready_for_next_controller(&mut self) -> bool {
        (**self).ready_for_next_controller()
    }
    fn controller_taken_back(&mut self) {
        (**self).controller_taken_back()
    }
}

impl<L: ControllerLink + ?Sized> ControllerLink for Box<L> {
    fn connect(
        &mut self,
        hello: &JointCommand,
        deadline: Instant,
    ) -> Result<PlantState, TransportError> {
        (**self).connect(hello, deadline)
    }
    fn recv_state(&mut self, deadline: Instant) -> Result<PlantState, TransportError> {
        (**self).recv_state(deadline)
    }
    fn send_command(&mut self, cmd: &JointCommand) -> Result<(), TransportError> {
        (**self).send_command(cmd)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    fn timeout(started: Instant) -> TransportError {
        TransportError::Timeout {
            run: "r".into(),
            peer: Role::Plant,
            waited_ms: started.elapsed().as_millis() as u64,
        }
    }

    #[test]
    fn a_peer_that_answers_at_once_gets_no_notice() {
        let mut notices = 0;
        let r = connect_with_notice(
            Instant::now() + Duration::from_secs(5),
            |_| Ok(7),
            || notices += 1,
        );
        assert_eq!(r.unwrap(), 7);
        assert_eq!(notices, 0);
    }

    #[test]
    fn a_late_peer_gets_one_notice_after_the_first_second_and_is_still_awaited() {
        let start = Instant::now();
        let mut attempts = Vec::new();
        let mut notices = 0;
        let r = connect_with_notice(
            start + Duration::from_secs(60),
            |until| {
                attempts.push(until);
                if attempts.len() == 1 {
                    Err(timeout(start))
                } else {
                    Ok("connected")
                }
            },
            || notices += 1,
        );
        assert_eq!(r.unwrap(), "connected");
        assert_eq!(notices, 1);
        assert_eq!(attempts.len(), 2);
        // The first attempt ends at the notice, the second at the caller's deadline.
        assert!(attempts[0] <= start + WAIT_NOTICE_AFTER + Duration::from_millis(50));
        assert_eq!(attempts[1], start + Duration::from_secs(60));
    }

    #[test]
    fn a_timeout_after_the_notice_reports_the_whole_wait() {
        let start = Instant::now();
        let mut first = true;
        let r: Result<(), _> = connect_with_notice(
            start + Duration::from_millis(1300),
            |until| {
                // Each attempt waits out its deadline, as a link does, and reports only its
                // own wait.
                let me = Instant::now();
                std::thread::sleep(until.saturating_duration_since(me));
                first = false;
                Err(timeout(me))
            },
            || {},
        );
        assert!(!first);
        match r.unwrap_err() {
            TransportError::Timeout { waited_ms, .. } => {
                assert!(
                    waited_ms >= 1300,
                    "{waited_ms} ms: only the last attempt's wait"
                )
            }
            e => panic!("{e}"),
        }
    }

    #[test]
    fn every_transport_parses_back_from_its_name_and_an_unknown_one_lists_them() {
        for k in TransportKind::ALL {
            assert_eq!(k.as_str().parse::<TransportKind>(), Ok(k));
        }
        let e = "carrier-pigeon".parse::<TransportKind>().unwrap_err();
        assert!(
            e.contains("carrier-pigeon") && e.contains("iceoryx2"),
            "{e}"
        );
    }

    #[test]
    fn a_process_takes_the_launchers_ipc_for_iceoryx2_and_refuses_in_process_saying_whose_it_is() {
        assert_eq!("ipc".parse::<TransportKind>(), Ok(TransportKind::Iceoryx2));
        assert_eq!(
            " IPC ".parse::<TransportKind>(),
            Ok(TransportKind::Iceoryx2)
        );
        let e = "in-process".parse::<TransportKind>().unwrap_err();
        assert!(
            e.contains("cosim run --transport in-process") && e.contains("iceoryx2 or zenoh"),
            "{e}"
        );
    }
}
