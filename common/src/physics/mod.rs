//! The numerical core: robot model, dynamics, kinematics, null space, inverse kinematics and
//! task trajectories. Nothing here reads a file, a clock or a link; every function takes its
//! inputs as values and writes into buffers the caller owns.

pub mod dynamics;
pub mod ik;
pub mod linalg;
pub mod model;
pub mod null_space;
pub mod target;
pub mod trajectory;
