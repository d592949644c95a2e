//! Shared core of cosim, in layers that depend downwards only:
//!
//! - [`physics`]: the robot model and its rigid-body dynamics, kinematics, null space, inverse
//!   kinematics and task trajectories. Pure numerics on preallocated buffers: no files, no
//!   clock, no transport.
//! - [`formats`]: what is read from files: the TOML run configuration and the URDF importer.
//! - [`msg`]: the wire format, `#[repr(C)]` messages any language can lay out.
//! - [`wait`]: how a waiting side spends its time (spin, block, or both), a plain choice;
//!   [`named`] parses such choices by name; [`placement`] chooses it with the CPUs a run's
//!   processes go to.
//! - [`transport`]: the links that carry messages between plant and controller; the only
//!   module that names iceoryx2.
#![warn(missing_docs)]

pub mod formats;
pub mod msg;
pub mod named;
pub mod physics;
pub mod placement;
pub mod transport;
pub mod wait;
