//! [`PlantLink`] and [`ControllerLink`] over Zenoh, for a plant and a controller on different
//! hosts (docs/cross-host.md).
//!
//! The messages are those of iceoryx2, byte for byte (docs/protocol.md §3), as the payload of
//! Zenoh samples:
//!
//! | key expression                          | what                          | writer     |
//! |-----------------------------------------|-------------------------------|------------|
//! | `cosim/<run>/state`                     | [`PlantState`]                | plant      |
//! | `cosim/<run>/command`                   | [`JointCommand`]              | controller |
//! | `cosim/<run>/alive/plant/<zid>`         | liveliness token of the plant | plant      |
//! | `cosim/<run>/alive/controller/<zid>`    | liveliness token of a controller | controller |
//!
//! `<zid>` is the Zenoh session id of the process. The handshake, the run token, the waiting
//! and the timeouts are [`crate::transport::port`]'s, shared with iceoryx2. What Zenoh adds:
//!
//! * **Liveness.** Each side declares a liveliness token and watches the peer's. The peer is
//!   bound when exactly one token of its role is alive (at a hand-over the leaving controller
//!   and its successor can both be for a moment: neither is bound until one is left), and
//!   reported gone when the bound token disappears: at once when the peer's process exits or
//!   is killed (its TCP connections close), within the lease ([`LEASE`]) when its host or the
//!   network fails silently.
//! * **Duplicates.** A side that finds another live token of its own role when it opens (a
//!   second plant or controller of the run it can reach) refuses to start, naming the other.
//! * **Bad samples.** A sample whose size is not the message's is not cosim's: it is skipped,
//!   counted, and the first one reported on stderr.
//!
//! Publishers are express (no batching), of priority `RealTime`, and drop rather than block
//! when the transmit queue is full (a silent peer must not stall a real-time plant); Zenoh's
//! low-latency mode, faster, writes from the sending thread and blocks it instead, so it is
//! not used. Subscribers keep the newest [`SUBSCRIBER_BUFFER`] samples.

use std::collections::BTreeSet;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use ::zenoh::handlers::{RingChannel, RingChannelHandler};
use ::zenoh::liveliness::LivelinessToken;
use ::zenoh::pubsub::{Publisher, Subscriber};
use ::zenoh::qos::{CongestionControl, Priority};
use ::zenoh::sample::{Sample, SampleKind};
use ::zenoh::{Config, Session, Wait};
use bytemuck::Pod;

use super::port::{self, Port, Tuning};
use super::{validate_run_id, ControllerLink, PlantLink, Role, TransportError, ZenohOptions};
use crate::msg::{JointCommand, PlantState};

/// Samples a subscriber keeps; the oldest is dropped when full (as iceoryx2's safe overflow).
pub const SUBSCRIBER_BUFFER: usize = 8;

/// Lease of a Zenoh link unless a configuration file says otherwise: a peer that falls silent
/// (host down, cable pulled) is dropped after this long, its tokens with it. A process that
/// exits closes its connections and is noticed at once.
pub const LEASE: Duration = Duration::from_secs(2);

/// How long `open` looks for another live token of its own role.
pub const DUPLICATE_QUERY: Duration = Duration::from_millis(300);

/// How long a message Zenoh must not drop (a declaration, an undeclaration at close) may wait
/// for room in a link's transmit queue before Zenoh gives the link up (after which further
/// messages on it fail at once). Zenoh's default, 5 s, made closing a session whose link led to
/// a silent host (cable pulled, lease not yet run out) wait 5 s, and the plant's end with it.
/// Samples are sent with `CongestionControl::Drop` and wait at most Zenoh's `wait_before_drop`
/// (1 ms), so this bounds only the start and the end of a run; a link that cannot take one
/// message in this time is as good as dead. Set only when no Zenoh configuration file is
/// given, like [`LEASE`].
pub const WAIT_BEFORE_CLOSE: Duration = Duration::from_millis(500);

/// The Zenoh configuration `opts` describe (see [`ZenohOptions`]): a peer with a lease of
/// [`LEASE`], quick connection retries and [`WAIT_BEFORE_CLOSE`], unless a configuration file says
/// otherwise.
pub fn zenoh_config(opts: &ZenohOptions, run: &str) -> Result<Config, TransportError> {
    let setup = |what: &str, reason: String| TransportError::Setup {
        run: run.to_owned(),
        what: what.to_owned(),
        reason,
    };
    let mut config = match &opts.config {
        Some(path) => Config::from_file(path).map_err(|e| {
            setup(
                &format!("Zenoh configuration {}", path.display()),
                e.to_string(),
            )
        })?,
        None => {
            let mut c = Config::default();
            let lease = LEASE.as_millis().to_string();
            let wait_before_close = WAIT_BEFORE_CLOSE.as_micros().to_string();
            for (key, value) in [
                ("mode", "\"peer\""),
                ("transport/link/tx/lease", lease.as_str()),
                (
                    "transport/link/tx/queue/congestion_control/block/wait_before_close",
                    wait_before_close.as_str(),
                ),
                (
                    "connect/retry",
                    "{period_init_ms: 50, period_max_ms: 500, period_increase_factor: 2}",
                ),
            ] {
                c.insert_json5(key, value)
                    .map_err(|e| setup("the Zenoh configuration", format!("{key}: {e}")))?;
            }
            c
        }
    };
    let endpoints =
        |list: &[String]| serde_json::to_string(list).expect("a list of strings is JSON");
    for (key, list) in [
        ("listen/endpoints", &opts.listen),
        ("connect/endpoints", &opts.connect),
    ] {
        if !list.is_empty() {
            config
                .insert_json5(key, &endpoints(list))
                .map_err(|e| setup("the Zenoh endpoints", format!("{key} {list:?}: {e}")))?;
        }
    }
    if opts.config.is_none() && !(opts.listen.is_empty() && opts.connect.is_empty()) {
        for key in ["scouting/multicast/enabled", "scouting/gossip/enabled"] {
            config
                .insert_json5(key, "false")
                .map_err(|e| setup("the Zenoh configuration", format!("{key}: {e}")))?;
        }
    }
    Ok(config)
}

/// The key expressions of one run.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ZenohNames {
    /// The validated run id.
    pub run: String,
    /// `cosim/<run>/state`.
    pub state: String,
    /// `cosim/<run>/command`.
    pub command: String,
    /// `cosim/<run>/alive/plant`: the plant's liveliness tokens sit under it.
    pub alive_plant: String,
    /// `cosim/<run>/alive/controller`.
    pub alive_controller: String,
}

impl ZenohNames {
    /// Validates `run` and derives the keys from it.
    pub fn new(run: &str) -> Result<Self, TransportError> {
        validate_run_id(run)?;
        Ok(Self {
            run: run.to_owned(),
            state: format!("cosim/{run}/state"),
            command: format!("cosim/{run}/command"),
            alive_plant: format!("cosim/{run}/alive/plant"),
            alive_controller: format!("cosim/{run}/alive/controller"),
        })
    }

    /// Where the liveliness tokens of `role` sit.
    pub fn alive(&self, role: Role) -> &str {
        match role {
            Role::Plant => &self.alive_plant,
            Role::Controller => &self.alive_controller,
        }
    }
}

/// The peer's liveliness tokens as the watch has seen them. A token seen deleted stays gone:
/// the watch's replay of known tokens can deliver a token's `Put` after its `Delete`.
#[derive(Debug, Default)]
struct PeerTokens {
    alive: BTreeSet<String>,
    gone: BTreeSet<String>,
}

impl PeerTokens {
    fn seen(&mut self, key: String, kind: SampleKind) {
        match kind {
            SampleKind::Put if !self.gone.contains(&key) => {
                self.alive.insert(key);
            }
            SampleKind::Put => {}
            SampleKind::Delete => {
                self.alive.remove(&key);
                self.gone.insert(key);
            }
        }
    }
}

/// One side of a run over Zenoh.
struct Endpoint<Tx, Rx> {
    // `Drop` closes the session, which undeclares all of these at once.
    publisher: Publisher<'static>,
    subscriber: Subscriber<RingChannelHandler<Sample>>,
    _token: LivelinessToken,
    _watch: Subscriber<()>,
    session: Session,
    names: ZenohNames,
    role: Role,
    tuning: Tuning,
    /// The peer's tokens, kept by the liveliness subscriber's callback.
    live: Arc<Mutex<PeerTokens>>,
    /// The token of the peer bound so far.
    bound: Option<String>,
    peer_gone: Option<String>,
    last_liveness_check: Instant,
    /// Samples of the wrong size skipped so far.
    bad_samples: u64,
    _types: std::marker::PhantomData<(Tx, Rx)>,
}

impl<Tx: Pod, Rx: Pod> Endpoint<Tx, Rx> {
    fn open(
        run: &str,
        role: Role,
        tuning: &Tuning,
        opts: &ZenohOptions,
    ) -> Result<Self, TransportError> {
        let names = ZenohNames::new(run)?;
        let setup = |what: String, reason: String| TransportError::Setup {
            run: run.to_owned(),
            what,
            reason,
        };
        let session = ::zenoh::open(zenoh_config(opts, run)?)
            .wait()
            .map_err(|e| setup("the Zenoh session".into(), e.to_string()))?;
        let own_token = format!("{}/{}", names.alive(role), session.zid());
        let token = session
            .liveliness()
            .declare_token(own_token.clone())
            .wait()
            .map_err(|e| setup(format!("liveliness token {own_token}"), e.to_string()))?;
        // A second plant (or controller) of the run would answer the same Hellos and publish
        // on the same keys: refuse to be it.
        let others = session
            .liveliness()
            .get(format!("{}/*", names.alive(role)))
            .timeout(DUPLICATE_QUERY)
            .wait()
            .map_err(|e| setup(format!("query of {}/*", names.alive(role)), e.to_string()))?;
        while let Ok(reply) = others.recv() {
            if let Ok(sample) = reply.result() {
                let key = sample.key_expr().as_str();
                if key != own_token {
                    return Err(setup(
                        format!("liveliness token {own_token}"),
                        format!(
                            "run {run} already has a {role} ({key} is alive); this one is \
                             refused and the run in progress goes on. Stop the other {role}, \
                             or give this one another run id"
                        ),
                    ));
                }
            }
        }
        // The peer's tokens are watched before anything is received, so that the peer of the
        // first message is already known when it is looked up.
        let live = Arc::new(Mutex::new(PeerTokens::default()));
        let seen = Arc::clone(&live);
        let peer_keys = format!("{}/*", names.alive(role.peer()));
        let watch = session
            .liveliness()
            .declare_subscriber(peer_keys.clone())
            .history(true)
            .callback(move |sample: Sample| {
                let key = sample.key_expr().as_str().to_owned();
                seen.lock()
                    .unwrap_or_else(|e| e.into_inner())
                    .seen(key, sample.kind());
            })
            .wait()
            .map_err(|e| {
                setup(
                    format!("liveliness subscriber on {peer_keys}"),
                    e.to_string(),
                )
            })?;
        let (tx_key, rx_key) = match role {
            Role::Plant => (&names.state, &names.command),
            Role::Controller => (&names.command, &names.state),
        };
        let publisher = session
            .declare_publisher(tx_key.clone())
            // Never block the sender: a real-time plant must go on stepping when its peer's host
            // falls silent and TCP stops taking data. A sample is dropped only when the
            // transmit queue is full, which one message in flight (lockstep) never fills.
            .congestion_control(CongestionControl::Drop)
            .priority(Priority::RealTime)
            .express(true)
            .wait()
            .map_err(|e| setup(format!("publisher on {tx_key}"), e.to_string()))?;
        let subscriber = session
            .declare_subscriber(rx_key.clone())
            .with(RingChannel::new(SUBSCRIBER_BUFFER))
            .wait()
            .map_err(|e| setup(format!("subscriber on {rx_key}"), e.to_string()))?;
        Ok(Self {
            publisher,
            subscriber,
            _token: token,
            _watch: watch,
            session,
            names,
            role,
            tuning: tuning.clone().clamped(),
            live,
            bound: None,
            peer_gone: None,
            last_liveness_check: Instant::now(),
            bad_samples: 0,
            _types: std::marker::PhantomData,
        })
    }

    fn io_err(&self, op: &'static str, key: &str, reason: String) -> TransportError {
        TransportError::Io {
            run: self.names.run.clone(),
            op,
            service: key.to_owned(),
            reason,
        }
    }

    fn rx_key(&self) -> &str {
        match self.role {
            Role::Plant => &self.names.command,
            Role::Controller => &self.names.state,
        }
    }

    /// The message a sample carries, or `None` (counted) for one of another size.
    fn decode(&mut self, sample: &Sample) -> Option<Rx> {
        let bytes = sample.payload().to_bytes();
        match bytemuck::try_pod_read_unaligned::<Rx>(&bytes) {
            Ok(m) => Some(m),
            Err(_) => {
                self.bad_samples += 1;
                if self.bad_samples == 1 {
                    eprintln!(
                        "run {}: ignored a sample of {} bytes on {} (cosim's message there has \
                         {}): another program publishes on this run's key; later ones are \
                         ignored silently",
                        self.names.run,
                        bytes.len(),
                        self.rx_key(),
                        std::mem::size_of::<Rx>()
                    );
                }
                None
            }
        }
    }
}

impl<Tx, Rx> Drop for Endpoint<Tx, Rx> {
    fn drop(&mut self) {
        // Closing tells the peer at once (its tokens of this session disappear) and frees the
        // listening endpoint for a link opened next. When a link's peer no longer reads, this
        // waits up to [`WAIT_BEFORE_CLOSE`], the flush of Zenoh's queue (its keep-alive period)
        // and the socket's linger (1 s, `.cargo/config.toml`).
        let _ = self.session.close().wait();
    }
}

impl<Tx: Pod, Rx: Pod> Port for Endpoint<Tx, Rx> {
    type Tx = Tx;
    type Rx = Rx;

    fn send(&mut self, msg: &Tx) -> Result<(), TransportError> {
        self.publisher
            .put(bytemuck::bytes_of(msg).to_vec())
            .wait()
            .map_err(|e| {
                let key = self.publisher.key_expr().as_str().to_owned();
                self.io_err("send", &key, e.to_string())
            })
    }

    fn try_recv(&mut self) -> Result<Option<Rx>, TransportError> {
        loop {
            match self.subscriber.try_recv() {
                Ok(Some(sample)) => {
                    if let Some(m) = self.decode(&sample) {
                        return Ok(Some(m));
                    }
                }
                Ok(None) => return Ok(None),
                Err(e) => {
                    let key = self.rx_key().to_owned();
                    return Err(self.io_err("receive", &key, e.to_string()));
                }
            }
        }
    }

    fn block(&mut self, slice: Duration) -> Result<Option<Rx>, TransportError> {
        match self.subscriber.recv_timeout(slice) {
            Ok(Some(sample)) => Ok(self.decode(&sample)),
            Ok(None) => Ok(None),
            Err(e) => {
                let key = self.rx_key().to_owned();
                Err(self.io_err("receive", &key, e.to_string()))
            }
        }
    }

    /// Binds the peer when exactly one token of its role is alive; reports it gone when the
    /// bound token has disappeared.
    fn check_peer(&mut self) {
        self.last_liveness_check = Instant::now();
        let tokens = self.live.lock().unwrap_or_else(|e| e.into_inner());
        let live = &tokens.alive;
        match &self.bound {
            Some(token) if !live.contains(token) => {
                self.peer_gone = Some(format!(
                    "its liveliness token {token} disappeared: the process ended, closed its \
                     session, or its host was unreachable for the lease of {} s",
                    LEASE.as_secs()
                ));
            }
            Some(_) => {}
            None if live.len() == 1 => self.bound = live.iter().next().cloned(),
            None => {}
        }
    }

    fn forget_peer(&mut self) {
        self.bound = None;
        self.peer_gone = None;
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
        &self.tuning
    }
}

/// The plant's end of a Zenoh link: publishes [`PlantState`], receives [`JointCommand`].
pub struct ZenohPlantLink {
    ep: Endpoint<PlantState, JointCommand>,
}

impl ZenohPlantLink {
    /// Opens the plant side of run `run_id`: a Zenoh session as `opts` say, its liveliness
    /// token (refused if another plant of the run is alive), publisher and subscribers. The
    /// controller may start before or after.
    pub fn open(
        run_id: &str,
        tuning: &Tuning,
        opts: &ZenohOptions,
    ) -> Result<Self, TransportError> {
        Ok(Self {
            ep: Endpoint::open(run_id, Role::Plant, tuning, opts)?,
        })
    }

    /// The key expressions this link uses.
    pub fn names(&self) -> &ZenohNames {
        &self.ep.names
    }
}

impl std::fmt::Debug for ZenohPlantLink {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ZenohPlantLink")
            .field("run", &self.ep.names.run)
            .finish_non_exhaustive()
    }
}

impl PlantLink for ZenohPlantLink {
    /// The handshake of `transport::port::plant_connect`.
    fn connect(
        &mut self,
        hello: &PlantState,
        deadline: Instant,
    ) -> Result<JointCommand, TransportError> {
        port::plant_connect(&mut self.ep, hello, deadline)
    }

    fn send_state(&mut self, state: &PlantState) -> Result<(), TransportError> {
        self.ep.send(state)
    }

    fn recv_command(&mut self, deadline: Instant) -> Result<JointCommand, TransportError> {
        port::recv(&mut self.ep, deadline, None)
    }

    /// The gone controller's token stays gone (a deleted token is never taken for alive
    /// again); the next controller's token binds as at the start.
    fn ready_for_next_controller(&mut self) -> bool {
        self.ep.forget_peer();
        true
    }

    /// An earlier controller whose token is still alive (its host silent within the lease, or
    /// one handing over) is no longer watched: the new one binds once it is the only one.
    fn controller_taken_back(&mut self) {
        port::rebind(&mut self.ep);
    }
}

/// The controller's end of a Zenoh link: receives [`PlantState`], publishes [`JointCommand`].
pub struct ZenohControllerLink {
    ep: Endpoint<JointCommand, PlantState>,
    handshake: port::ControllerHandshake,
}

impl ZenohControllerLink {
    /// Opens the controller side of run `run_id` (see [`ZenohPlantLink::open`]).
    pub fn open(
        run_id: &str,
        tuning: &Tuning,
        opts: &ZenohOptions,
    ) -> Result<Self, TransportError> {
        Ok(Self {
            ep: Endpoint::open(run_id, Role::Controller, tuning, opts)?,
            handshake: port::ControllerHandshake::default(),
        })
    }

    /// The key expressions this link uses.
    pub fn names(&self) -> &ZenohNames {
        &self.ep.names
    }
}

impl std::fmt::Debug for ZenohControllerLink {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ZenohControllerLink")
            .field("run", &self.ep.names.run)
            .field("connected", &self.handshake.connected())
            .finish_non_exhaustive()
    }
}

impl ControllerLink for ZenohControllerLink {
    /// The handshake of `transport::port::ControllerHandshake::connect`.
    fn connect(
        &mut self,
        hello: &JointCommand,
        deadline: Instant,
    ) -> Result<PlantState, TransportError> {
        self.handshake.connect(&mut self.ep, hello, deadline)
    }

    fn recv_state(&mut self, deadline: Instant) -> Result<PlantState, TransportError> {
        self.handshake.recv_state(&mut self.ep, deadline)
    }

    fn send_command(&mut self, cmd: &JointCommand) -> Result<(), TransportError> {
        self.ep.send(cmd)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::msg::Header;

    fn free_endpoint() -> String {
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .and_then(|l| l.local_addr())
            .expect("a free port")
            .port();
        format!("tcp/127.0.0.1:{port}")
    }

    /// `.cargo/config.toml` builds the workspace with Zenoh's TCP linger at 1 s
    /// (docs/cross-host.md); a build without it would hold a plant's end for 10 s when its
    /// controller's host fell silent.
    #[test]
    fn the_build_sets_zenoh_s_tcp_linger_to_one_second() {
        assert_eq!(option_env!("TCP_LINGER_TIMEOUT"), Some("1"));
    }

    /// A sample of another size on the command key is not a command: the plant skips and
    /// counts it, and still receives the well-formed command that follows.
    #[test]
    fn a_sample_of_the_wrong_size_is_skipped_and_counted() {
        let endpoint = free_endpoint();
        let run = format!("zbad-{}", std::process::id());
        let mut plant = ZenohPlantLink::open(
            &run,
            &Tuning::default(),
            &ZenohOptions {
                listen: vec![endpoint.clone()],
                ..ZenohOptions::default()
            },
        )
        .unwrap();
        let mut other = zenoh_config(
            &ZenohOptions {
                connect: vec![endpoint],
                ..ZenohOptions::default()
            },
            &run,
        )
        .unwrap();
        other.insert_json5("mode", "\"peer\"").unwrap();
        let session = ::zenoh::open(other).wait().unwrap();
        let key = plant.names().command.clone();
        let publisher = session.declare_publisher(key).wait().unwrap();
        let good = JointCommand::zeroed(Header {
            step: 7,
            ..Header::default()
        });
        // Until the subscription has reached the other session, samples are lost: send
        // the pair until the good one arrives.
        let deadline = Instant::now() + Duration::from_secs(10);
        let got = loop {
            publisher.put(vec![0u8; 17]).wait().unwrap();
            publisher
                .put(bytemuck::bytes_of(&good).to_vec())
                .wait()
                .unwrap();
            match plant.recv_command(Instant::now() + Duration::from_millis(100)) {
                Ok(c) => break c,
                Err(TransportError::Timeout { .. }) if Instant::now() < deadline => {}
                Err(e) => panic!("{e}"),
            }
        };
        assert_eq!(got, good);
        assert!(plant.ep.bad_samples >= 1, "{}", plant.ep.bad_samples);
    }
}
