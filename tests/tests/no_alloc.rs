//! The per-step work of both sides allocates nothing: a counting global allocator watches one
//! hundred lockstep steps of the plant and of every controller after a warm-up step.

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};

use cosim_common::formats::config::RunConfig;
use cosim_common::msg::Header;
use cosim_controller::runtime::ControllerRuntime;
use cosim_controller::ControllerKind;
use cosim_plant::Plant;
use cosim_tests::workspace_file;

struct Counting;

static ALLOCS: AtomicUsize = AtomicUsize::new(0);

// SAFETY: forwards to the system allocator unchanged, only counting calls.
#[allow(unsafe_code)]
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        ALLOCS.fetch_add(1, Ordering::Relaxed);
        // SAFETY: same contract as the caller's.
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: same contract as the caller's.
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        ALLOCS.fetch_add(1, Ordering::Relaxed);
        // SAFETY: same contract as the caller's.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

/// Steps `window` of a run of `config` (after the steps before it), counting allocations.
fn allocations_in(config: &str, window: std::ops::Range<u64>) {
    let cfg = RunConfig::from_file(&workspace_file(config)).unwrap();
    let model = cfg.model().unwrap();
    let n = model.dof();
    let hello = Header::for_run(&model, cfg.dt_ns());
    for kind in ControllerKind::ALL
        .into_iter()
        .filter(|k| k.allocation_free())
    {
        let mut plant = Plant::from_config(&cfg).unwrap();
        let mut ctrl = ControllerRuntime::new(&cfg, &model, kind).unwrap();
        let mut counted = 0;
        for k in 0..window.end {
            let before = ALLOCS.load(Ordering::Relaxed);
            let state = plant.observe(&hello);
            let cmd = ctrl.respond(&state).unwrap();
            let _ = plant.task_state();
            let _ = plant.allocation_effect(&cmd.tau_raw[..n], &cmd.tau[..n]);
            plant.advance(&cmd.tau[..n]).unwrap();
            if window.contains(&k) {
                counted += ALLOCS.load(Ordering::Relaxed) - before;
            }
        }
        assert_eq!(
            counted,
            0,
            "{config} {}: {counted} allocations in {} steps",
            kind.name(),
            window.end - window.start
        );
    }
}

#[test]
fn lockstep_steps_allocate_nothing() {
    // The paper arm on the saturated part of the circle.
    allocations_in("configs/paper.toml", 800..900);
    // The 7-DOF arm (r = 4, propagated null basis) while joint 2 saturates (t ≈ 1.4-1.65 s).
    allocations_in("configs/panda.toml", 1400..1500);
    // Joint 2 weaker still: SNS searches its saturated sets (and the reconstruction falls
    // back to least squares) on these steps.
    allocations_in("configs/panda-infeasible.toml", 1400..1500);
}
