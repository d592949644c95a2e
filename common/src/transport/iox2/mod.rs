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

use super::port;
use super::{ControllerLink, PlantLink, Role, TransportError};
use crate::msg::{JointCommand, PlantState};

type PubSubFactory<S, T> = publish_subscribe::PortFactory<S, T, ()>;
type EventFactory<S> = event::PortFactory<S>;

pub use super::port::{Tuning, MAX_WAIT_SLICE, MIN_BLOCKING_WAIT};
pub use super::{validate_run_id, MAX_RUN_ID_LEN};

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
pub use setup::{
    cleanup_dead_nodes, cleanup_dead_nodes_bounded, iox2_config, CLEANUP_WAIT, DEAD_SLOT_WAIT,
};

/// The plant's end of an iceoryx2 link: publishes [`PlantState`], receives [`JointCommand`].
pub struct Iox2PlantLink<S: Service> {
    ep: Endpoint<S, PlantState, JointCommand>,
}

impl<S: Service> Iox2PlantLink<S> {
    /// Opens the plant side of run `run_id` with default [`Tuning`]: validates the id,
    /// removes stale resources of dead nodes, creates node `cosim/<run>/plant` and opens or
    /// creates the run's services. The controller may start before or after.
    pub fn open(run_id: &str) -> Result<Self, TransportError> {
        Self::open_with(run_id, &Tuning::default())
    }

    /// Like [`Iox2PlantLink::open`] with explicit options.
    pub fn open_with(run_id: &str, opts: &Tuning) -> Result<Self, TransportError> {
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
    /// The handshake of `transport::port::plant_connect`: the `Hello` again every `hello_period` until
    /// a controller of this run answers.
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

    /// Never: the dead controller's node and ports are cleaned up by opening the link anew.
    fn ready_for_next_controller(&mut self) -> bool {
        false
    }

    fn controller_taken_back(&mut self) {
        port::rebind(&mut self.ep);
    }
}

/// The controller's end of an iceoryx2 link: receives [`PlantState`], publishes
/// [`JointCommand`].
pub struct Iox2ControllerLink<S: Service> {
    ep: Endpoint<S, JointCommand, PlantState>,
    handshake: port::ControllerHandshake,
}

impl<S: Service> Iox2ControllerLink<S> {
    /// Opens the controller side of run `run_id` with default [`Tuning`]: validates the
    /// id, removes stale resources of dead nodes, creates node `cosim/<run>/controller` and
    /// opens or creates the run's services. The plant may start before or after.
    pub fn open(run_id: &str) -> Result<Self, TransportError> {
        Self::open_with(run_id, &Tuning::default())
    }

    /// Like [`Iox2ControllerLink::open`] with explicit options.
    pub fn open_with(run_id: &str, opts: &Tuning) -> Result<Self, TransportError> {
        Ok(Self {
            ep: Endpoint::open(run_id, Role::Controller, opts)?,
            handshake: port::ControllerHandshake::default(),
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
            .field("connected", &self.handshake.connected())
            .finish_non_exhaustive()
    }
}

impl<S: Service> ControllerLink for Iox2ControllerLink<S> {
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
