//! Shared core of cosim: the robot model and its rigid-body dynamics, the task trajectories, the
//! run configuration, the wire messages and the iceoryx2 transport.
//!
//! The numerical parts (`model`, `dynamics`, `null_space`, `linalg`, `trajectory`) are pure functions without
//! I/O; `transport` is the only module that touches iceoryx2; `config` and `urdf` read files.
#![warn(missing_docs)]

pub mod config;
pub mod dynamics;
pub mod ik;
pub mod linalg;
pub mod model;
pub mod msg;
pub mod null_space;
pub mod trajectory;
pub mod transport;
pub mod urdf;
