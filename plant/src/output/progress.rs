//! What a running plant shows on stderr: a progress bar for a run that lasts longer than
//! [`SHOW_AFTER`] where stderr is a terminal, and elsewhere (a pipe, a file, a CI log) a line
//! every [`LINE_EVERY`] (`cosim plant: run R: step 4000 of 20000 (20 %)`); and a line when it
//! has waited [`cosim_common::transport::WAIT_NOTICE_AFTER`] for a controller (wherever
//! stderr goes). `quiet` shows none of them.
//!
//! The step loop only stores the step number in an atomic: a thread of its own draws the bar
//! ten times a second, so the loop neither allocates nor locks for it (the real-time plant
//! keeps its no-allocation guarantee).

use std::io::IsTerminal;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

use super::{Recorder, StepRecord};

/// A run shorter than this shows no bar.
pub const SHOW_AFTER: Duration = Duration::from_secs(2);

/// How often the bar is redrawn.
const REDRAW: Duration = Duration::from_millis(100);

/// How often a progress line is printed where stderr is no terminal (the first after as
/// long).
pub const LINE_EVERY: Duration = Duration::from_secs(5);

#[derive(Debug, Default)]
struct Shared {
    /// Steps recorded so far.
    steps: AtomicU64,
    done: AtomicBool,
    /// A line to print above the bar.
    notice: Mutex<Option<String>>,
}

/// The progress display of one plant run (see the module documentation); a [`Recorder`]
/// that writes nothing.
#[derive(Debug)]
pub struct Progress {
    shared: Arc<Shared>,
    drawer: Option<JoinHandle<()>>,
    run: String,
    who: &'static str,
    quiet: bool,
}

impl Progress {
    /// The display of run `run` of `total` steps, its lines prefixed with `who` (e.g.
    /// `cosim plant`). Unless `quiet`: the bar where stderr is a terminal, lines elsewhere.
    pub fn new(run: &str, total: u64, who: &'static str, quiet: bool) -> Self {
        let shared = Arc::new(Shared::default());
        let terminal = std::io::stderr().is_terminal();
        let drawer = (!quiet).then(|| {
            let shared = Arc::clone(&shared);
            let prefix = format!("{who}: run {run}");
            std::thread::Builder::new()
                .name("cosim-progress".into())
                .spawn(move || {
                    if terminal {
                        draw(&shared, total, prefix)
                    } else {
                        print_lines(&shared, total, &prefix, LINE_EVERY)
                    }
                })
                .ok()
        });
        Self {
            shared,
            drawer: drawer.flatten(),
            run: run.to_owned(),
            who,
            quiet,
        }
    }

    /// Stops the drawing thread and clears the bar.
    fn stop(&mut self) {
        self.shared.done.store(true, Ordering::Relaxed);
        if let Some(t) = self.drawer.take() {
            let _ = t.join();
        }
    }
}

/// The drawing thread: a hidden bar until [`SHOW_AFTER`], then redrawn every [`REDRAW`]
/// from the shared step count, with any notice printed above it.
fn draw(shared: &Shared, total: u64, prefix: String) {
    let start = Instant::now();
    let bar = ProgressBar::with_draw_target(Some(total), ProgressDrawTarget::hidden());
    bar.set_style(
        ProgressStyle::with_template("{prefix} [{wide_bar}] {pos}/{len} steps, {eta} left")
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    bar.set_prefix(prefix);
    let mut shown = false;
    loop {
        let done = shared.done.load(Ordering::Relaxed);
        if let Some(line) = shared.notice.lock().ok().and_then(|mut n| n.take()) {
            if shown {
                bar.println(line);
            } else {
                eprintln!("{line}");
            }
        }
        if done {
            break;
        }
        if !shown && start.elapsed() >= SHOW_AFTER {
            bar.set_draw_target(ProgressDrawTarget::stderr());
            shown = true;
        }
        bar.set_position(shared.steps.load(Ordering::Relaxed));
        std::thread::sleep(REDRAW);
    }
    bar.finish_and_clear();
}

/// The line-printing thread, where stderr is no terminal: any notice at once, and the step
/// reached every `every`.
fn print_lines(shared: &Shared, total: u64, prefix: &str, every: Duration) {
    let mut next = Instant::now() + every;
    loop {
        if let Some(line) = shared.notice.lock().ok().and_then(|mut n| n.take()) {
            eprintln!("{line}");
        }
        if shared.done.load(Ordering::Relaxed) {
            break;
        }
        if Instant::now() >= next {
            eprintln!(
                "{}",
                progress_line(prefix, shared.steps.load(Ordering::Relaxed), total)
            );
            next += every;
        }
        std::thread::sleep(REDRAW);
    }
}

/// `PREFIX: step K of N (P %)`.
fn progress_line(prefix: &str, steps: u64, total: u64) -> String {
    let percent = if total == 0 {
        100.0
    } else {
        100.0 * steps as f64 / total as f64
    };
    format!("{prefix}: step {steps} of {total} ({percent:.0} %)")
}

impl Recorder for Progress {
    fn record(&mut self, rec: &StepRecord, _write_row: bool) -> std::io::Result<()> {
        self.shared.steps.store(rec.step + 1, Ordering::Relaxed);
        Ok(())
    }

    fn waiting_for_controller(&mut self, step: u64) {
        if self.quiet {
            return;
        }
        let at = if step == 0 {
            String::new()
        } else {
            format!(" to drive from step {step}")
        };
        let line = format!(
            "{}: run {}: waiting for a controller{at} (one started with --run {} and the \
             same configuration; see docs/controllers.md)",
            self.who, self.run, self.run
        );
        match &self.drawer {
            Some(_) => {
                if let Ok(mut n) = self.shared.notice.lock() {
                    *n = Some(line);
                }
            }
            None => eprintln!("{line}"),
        }
    }

    fn flush(&mut self) -> std::io::Result<()> {
        self.stop();
        Ok(())
    }
}

impl Drop for Progress {
    fn drop(&mut self) {
        self.stop();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_progress_line_says_the_step_reached_of_how_many() {
        assert_eq!(
            progress_line("cosim plant: run r", 4000, 20000),
            "cosim plant: run r: step 4000 of 20000 (20 %)"
        );
        assert_eq!(progress_line("p", 0, 0), "p: step 0 of 0 (100 %)");
    }
}
