//! The `cosim` launcher: runs a plant and a controller as two processes over iceoryx2 (or in
//! one process), and reproduces the paper's numerical section.
//!
//! `cosim` is a multi-call binary: `cosim plant …` and `cosim controller …` are the same
//! programs as `cosim-plant` and `cosim-controller` (they call the same library functions), so
//! the launcher spawns its own executable for both children and never depends on where cargo
//! put the other binaries. `cosim bench` runs the harness of the `cosim-bench` crate, whose
//! child processes are `cosim bench --child …` again.
//!
//! [`cli`] parses the arguments into the plain types of [`supervisor`] (one run), [`paper`]
//! (the paper's three scenarios), [`sweep`] (a family of runs), [`compare`] (controllers side
//! by side) and `cosim_bench`; it is the
//! only module that knows clap. [`new`] writes a controller crate of one's own.
#![warn(missing_docs)]

pub mod check;
pub mod cli;
pub mod compare;
pub mod new;
pub mod paper;
pub mod replay;
pub mod supervisor;
pub mod sweep;
