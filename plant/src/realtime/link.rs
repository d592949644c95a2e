//! Replacing the link to the controller while the run goes on.

use std::time::Instant;

use cosim_common::msg::{JointCommand, PlantState};
use cosim_common::transport::{PlantLink, Role, TransportError};

use crate::PlantError;

/// Opens a (new) link to the controller; called at start, and after a dead peer or a failed
/// link where the link cannot take the next controller itself
/// ([`PlantLink::ready_for_next_controller`]).
pub type LinkOpener<'a> = dyn FnMut() -> Result<Box<dyn PlantLink>, TransportError> + 'a;

/// Stands in for the link between closing a dead controller's link and opening the next one.
struct Closed;

impl PlantLink for Closed {
    fn connect(&mut self, _: &PlantState, _: Instant) -> Result<JointCommand, TransportError> {
        Err(Closed::gone())
    }
    fn send_state(&mut self, _: &PlantState) -> Result<(), TransportError> {
        Err(Closed::gone())
    }
    fn recv_command(&mut self, _: Instant) -> Result<JointCommand, TransportError> {
        Err(Closed::gone())
    }
    fn ready_for_next_controller(&mut self) -> bool {
        false
    }
    fn controller_taken_back(&mut self) {}
}

impl Closed {
    fn gone() -> TransportError {
        TransportError::PeerGone {
            run: String::new(),
            peer: Role::Controller,
            detail: "the link is being re-opened".into(),
        }
    }
}

/// Closes `link` and opens a fresh one in its place, at step `k`. The old link is closed first,
/// so that the new one needs no spare publisher or subscriber slot.
pub(super) fn reopen(
    link: &mut Box<dyn PlantLink>,
    open: &mut LinkOpener<'_>,
    k: u64,
) -> Result<(), PlantError> {
    drop(std::mem::replace(link, Box::new(Closed)));
    *link = open().map_err(|e| PlantError::from_link(k, e))?;
    Ok(())
}
