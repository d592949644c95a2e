//! [`Tee`]: one [`Recorder`] that passes everything to several.

use super::{Event, Recorder, StepRecord, Timing};

/// Passes every step, event and timing to each of its recorders, in the order they were
/// added, stopping at the first error.
#[derive(Default)]
pub struct Tee {
    parts: Vec<Box<dyn Recorder + Send>>,
}

impl std::fmt::Debug for Tee {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Tee({} recorders)", self.parts.len())
    }
}

impl Tee {
    /// A tee without recorders (records go nowhere).
    pub fn new() -> Self {
        Self::default()
    }

    /// Adds `recorder` after the others.
    #[must_use]
    pub fn with(mut self, recorder: impl Recorder + Send + 'static) -> Self {
        self.parts.push(Box::new(recorder));
        self
    }

    /// How many recorders it feeds.
    pub fn len(&self) -> usize {
        self.parts.len()
    }

    /// Whether it feeds none.
    pub fn is_empty(&self) -> bool {
        self.parts.is_empty()
    }
}

impl Recorder for Tee {
    fn record(&mut self, rec: &StepRecord, write_row: bool) -> std::io::Result<()> {
        self.parts
            .iter_mut()
            .try_for_each(|p| p.record(rec, write_row))
    }

    fn event(&mut self, event: &Event<'_>) -> std::io::Result<()> {
        self.parts.iter_mut().try_for_each(|p| p.event(event))
    }

    fn timing(&mut self, timing: &Timing) -> std::io::Result<()> {
        self.parts.iter_mut().try_for_each(|p| p.timing(timing))
    }

    fn waiting_for_controller(&mut self, step: u64) {
        for p in &mut self.parts {
            p.waiting_for_controller(step);
        }
    }

    fn controller_compute(&mut self, seconds: f64) {
        for p in &mut self.parts {
            p.controller_compute(seconds);
        }
    }

    /// Flushes every recorder, also those after one that failed; returns the first error.
    fn flush(&mut self) -> std::io::Result<()> {
        let mut first = Ok(());
        for p in &mut self.parts {
            let r = p.flush();
            if first.is_ok() {
                first = r;
            }
        }
        first
    }
}
