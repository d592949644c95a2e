//! The in-process link: the plant loop calls the controller directly, through the same
//! [`PlantLink`] interface and the same [`ControllerRuntime`] code as a two-process run. It is
//! the reference of the determinism tests (`--transport in-process`).

use std::time::Instant;

use cosim_common::msg::{Header, JointCommand, MsgKind, PlantState};
use cosim_common::transport::{PlantLink, Role, TransportError};

use crate::runtime::ControllerRuntime;

/// A [`PlantLink`] whose peer is a controller in the same thread.
#[derive(Debug)]
pub struct InProcessLink {
    runtime: ControllerRuntime,
    pending: Option<JointCommand>,
    failure: Option<String>,
    run: String,
}

impl InProcessLink {
    /// Wraps a controller runtime; `run` names the run in error messages.
    pub fn new(runtime: ControllerRuntime, run: impl Into<String>) -> Self {
        Self {
            runtime,
            pending: None,
            failure: None,
            run: run.into(),
        }
    }
}

impl PlantLink for InProcessLink {
    fn connect(
        &mut self,
        hello: &PlantState,
        _deadline: Instant,
    ) -> Result<JointCommand, TransportError> {
        self.runtime.bind(&hello.header);
        Ok(self.runtime.hello_message())
    }

    fn send_state(&mut self, state: &PlantState) -> Result<(), TransportError> {
        match state.header.msg_kind() {
            Some(MsgKind::Step) => match self.runtime.respond(state) {
                Ok(cmd) => self.pending = Some(cmd),
                Err(e) => {
                    self.failure = Some(e.to_string());
                    self.pending = Some(JointCommand::abort(
                        Header::with(&self.runtime.hello(), MsgKind::Abort, state.header.step),
                        &format!("controller: {e}"),
                    ));
                }
            },
            // The in-process controller acknowledges End and Abort at once.
            Some(MsgKind::End | MsgKind::Abort) => {
                self.pending = Some(JointCommand::zeroed(Header::with(
                    &self.runtime.hello(),
                    MsgKind::End,
                    state.header.step,
                )));
            }
            _ => self.pending = None,
        }
        Ok(())
    }

    fn recv_command(&mut self, _deadline: Instant) -> Result<JointCommand, TransportError> {
        match self.pending.take() {
            Some(cmd) => Ok(cmd),
            None => Err(TransportError::PeerGone {
                run: self.run.clone(),
                peer: Role::Controller,
                detail: self
                    .failure
                    .clone()
                    .unwrap_or_else(|| "no state was sent to answer".into()),
            }),
        }
    }

    /// Never: the controller lives in this process, and one that failed is not replaced.
    fn ready_for_next_controller(&mut self) -> bool {
        false
    }

    fn controller_taken_back(&mut self) {}
}

impl InProcessLink {
    /// The controller's failure message, if it failed.
    pub fn failure(&self) -> Option<&str> {
        self.failure.as_deref()
    }
}
