//! The real-time plant loop allocates nothing per step in its steady state: the real loop
//! (`run_realtime`) with its real recorders (`RunOutputs` writing into a temporary directory)
//! runs over iceoryx2 `local::Service` links against a controller answering from another
//! thread, and a counting global allocator counts the allocations made on the plant's thread.
//! Setup and the first steps (warm-up) are not judged, nor steps with an event (a missed or
//! late command on a busy machine formats text on purpose); every other step must make none.
//!
//! Allocations inside the link's own calls are the transport's and are counted apart: with
//! iceoryx2 0.10 every published sample allocates (the publisher's loan creates a reference
//! counted handle), and a wait longer than a wait slice looks the peer up in the node list.
//! They are reported, not judged here.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::time::{Instant, SystemTime, UNIX_EPOCH};

use cosim_common::formats::config::RunConfig;
use cosim_common::msg::{JointCommand, PlantState};
use cosim_common::transport::iox2::{Iox2ControllerLink, Iox2PlantLink};
use cosim_common::transport::{PlantLink, TransportError};
use cosim_controller::runtime::{ControllerRuntime, Timeouts};
use cosim_controller::ControllerKind;
use cosim_plant::output::{Event, Recorder, RunOutputs, StepRecord, Timing};
use cosim_plant::realtime::run_realtime;
use cosim_plant::PlantSpec;
use cosim_tests::workspace_file;
use iceoryx2::prelude::local;

// Thread locals with a constant initialiser and no destructor need no allocation themselves.
thread_local! {
    // Whether allocations of this thread are counted.
    static COUNTING: Cell<bool> = const { Cell::new(false) };
    // Whether this thread is inside a call of the link (see `Attributed`).
    static IN_LINK: Cell<bool> = const { Cell::new(false) };
    // Allocations of this thread while counting, outside and inside link calls.
    static OWN: Cell<u64> = const { Cell::new(0) };
    static LINK: Cell<u64> = const { Cell::new(0) };
}

/// Counts an allocation if this thread counts (`try_with`: a thread being torn down does not
/// fail).
fn note_allocation() {
    let _ = COUNTING.try_with(|on| {
        if on.get() {
            let counter = if IN_LINK.with(Cell::get) { &LINK } else { &OWN };
            let _ = counter.try_with(|n| n.set(n.get() + 1));
        }
    });
}

/// Allocations counted so far: the plant's own and those inside link calls.
fn allocations() -> (u64, u64) {
    (OWN.with(Cell::get), LINK.with(Cell::get))
}

/// The real link, with the allocations inside its calls booked as the transport's.
struct Attributed(Box<dyn PlantLink>);

impl Attributed {
    fn call<T>(&mut self, f: impl FnOnce(&mut dyn PlantLink) -> T) -> T {
        IN_LINK.with(|c| c.set(true));
        let r = f(self.0.as_mut());
        IN_LINK.with(|c| c.set(false));
        r
    }
}

impl PlantLink for Attributed {
    fn connect(
        &mut self,
        hello: &PlantState,
        deadline: Instant,
    ) -> Result<JointCommand, TransportError> {
        self.call(|l| l.connect(hello, deadline))
    }
    fn send_state(&mut self, state: &PlantState) -> Result<(), TransportError> {
        self.call(|l| l.send_state(state))
    }
    fn recv_command(&mut self, deadline: Instant) -> Result<JointCommand, TransportError> {
        self.call(|l| l.recv_command(deadline))
    }
    fn ready_for_next_controller(&mut self) -> bool {
        self.call(|l| l.ready_for_next_controller())
    }
    fn controller_taken_back(&mut self) {
        self.call(|l| l.controller_taken_back())
    }
}

struct Counting;

// SAFETY: every call is forwarded unchanged to the system allocator, which upholds the
// `GlobalAlloc` contract; the counting touches only const-initialised thread locals without
// destructors, which neither allocate nor unwind.
#[allow(unsafe_code)]
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        note_allocation();
        // SAFETY: same contract as the caller's.
        unsafe { System.alloc(layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        note_allocation();
        // SAFETY: same contract as the caller's.
        unsafe { System.alloc_zeroed(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: same contract as the caller's.
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        note_allocation();
        // SAFETY: same contract as the caller's.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

/// Passes everything to the run's outputs and, at the end of each step (its timing, the last
/// thing the loop records), books the allocations made on this thread since the previous
/// step. Its own bookkeeping allocates nothing (the list of offenders is sized up front).
struct Watch {
    inner: RunOutputs,
    warmup: u64,
    last: (u64, u64),
    event_in_step: bool,
    steady_steps: u64,
    /// Steady steps in which the plant's own code allocated: (step, allocations).
    offenders: Vec<(u64, u64)>,
    /// Allocations inside link calls during the steady steps.
    link_allocations: u64,
}

impl Recorder for Watch {
    fn record(&mut self, rec: &StepRecord, write_row: bool) -> std::io::Result<()> {
        self.inner.record(rec, write_row)
    }

    fn event(&mut self, event: &Event<'_>) -> std::io::Result<()> {
        self.event_in_step = true;
        self.inner.event(event)
    }

    fn controller_compute(&mut self, seconds: f64) {
        self.inner.controller_compute(seconds);
    }

    fn timing(&mut self, timing: &Timing) -> std::io::Result<()> {
        self.inner.timing(timing)?;
        let now = allocations();
        let (own, link) = (now.0 - self.last.0, now.1 - self.last.1);
        self.last = now;
        if timing.step >= self.warmup && !std::mem::take(&mut self.event_in_step) {
            self.steady_steps += 1;
            self.link_allocations += link;
            if own > 0 && self.offenders.len() < self.offenders.capacity() {
                self.offenders.push((timing.step, own));
            }
        }
        Ok(())
    }

    fn flush(&mut self) -> std::io::Result<()> {
        self.inner.flush()
    }
}

#[test]
fn a_real_time_step_with_its_command_in_time_allocates_nothing_on_the_plant_thread() {
    let mut cfg = RunConfig::from_file(&workspace_file("configs/paper.toml")).unwrap();
    cfg.sim.duration = 1.0;
    // A generous budget and no loss: a slow controller on a busy machine makes events, not a
    // different loop.
    cfg.realtime.command_budget = 0.9;
    cfg.realtime.lost_after = u32::MAX;
    let model = cfg.model().unwrap();
    let steps = cfg.steps();
    let nanos = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.subsec_nanos())
        .unwrap_or(0);
    let run = format!("rt-noalloc-{}-{nanos}", std::process::id());
    let dir = std::env::temp_dir().join(&run);

    let controller = {
        let (cfg, model, run) = (cfg.clone(), model.clone(), run.clone());
        std::thread::spawn(move || {
            let mut link = Iox2ControllerLink::<local::Service>::open(&run).unwrap();
            let mut rt = ControllerRuntime::new(&cfg, &model, ControllerKind::Reconstruct).unwrap();
            cosim_controller::runtime::run(&mut rt, &mut link, Timeouts::from_config(&cfg))
        })
    };

    let outputs = RunOutputs::create(&dir, &run, "no-alloc", &model, cfg.sim.dt).unwrap();
    let mut watch = Watch {
        inner: outputs,
        warmup: steps / 10,
        last: (0, 0),
        event_in_step: false,
        steady_steps: 0,
        offenders: Vec::with_capacity(16),
        link_allocations: 0,
    };
    let spec = PlantSpec::new(&run, cfg.clone());
    let mut open = || {
        Iox2PlantLink::<local::Service>::open(&run)
            .map(|l| Box::new(Attributed(Box::new(l))) as Box<dyn PlantLink>)
    };
    COUNTING.with(|c| c.set(true));
    let result = run_realtime(&spec, &mut open, &mut watch);
    COUNTING.with(|c| c.set(false));
    let answered = controller.join().unwrap();
    result.unwrap();
    answered.unwrap();
    watch.flush().unwrap();
    std::fs::remove_dir_all(&dir).ok();

    assert!(
        watch.steady_steps >= steps / 10,
        "only {} of {steps} steps got their command in time without an event: too few to judge",
        watch.steady_steps
    );
    eprintln!(
        "{} steady steps judged; the link's own calls allocated {} times in them",
        watch.steady_steps, watch.link_allocations
    );
    assert!(
        watch.offenders.is_empty(),
        "steady steps that allocated (step, allocations): {:?} ({} steady steps judged)",
        watch.offenders,
        watch.steady_steps
    );
}
