//! Architecture invariant: a control tick allocates nothing. A counting global
//! allocator counts every allocation made while ticks run, for every controller.
#![allow(clippy::unwrap_used)]

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::atomic::{AtomicUsize, Ordering};

mod common;
use common::*;

use control_core::controller::{ControllerKind, DobKind, PassPlan};
use control_core::ilc::{Ilc, QFilter};

struct Counting;
static ALLOCATIONS: AtomicUsize = AtomicUsize::new(0);

thread_local! {
    // Only the thread running the ticks counts: the test harness's own threads may
    // allocate at any time. Const-initialised, so reading it never allocates.
    static COUNTING: Cell<bool> = const { Cell::new(false) };
}

fn count() {
    if COUNTING.try_with(|c| c.get()).unwrap_or(false) {
        ALLOCATIONS.fetch_add(1, Ordering::SeqCst);
    }
}

#[allow(unsafe_code)]
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        count();
        // SAFETY: forwarding to the system allocator with the caller's layout.
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        count();
        // SAFETY: ptr was allocated by System.alloc with this layout.
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

#[test]
fn a_control_tick_allocates_nothing() {
    let cut = cut();
    let mut ilc = Ilc::new(models(), QFilter::default(), T).unwrap();
    for kind in ControllerKind::ALL {
        for dob in [DobKind::Linear, DobKind::Robust] {
            let mut ctrl = controller(kind, dob);
            let plan =
                PassPlan::with_prediction(cut.joints.clone(), ilc.prediction(cut.len())).unwrap();
            let mut plants = plants_at(cut.joints.angles(0));
            ctrl.load(plan, plants.map(|p| p.position_rad()));
            let mut measured_rad = Vec::with_capacity(cut.len() + 5);
            let mut valve_ma = Vec::with_capacity(cut.len() + 5);
            let before = ALLOCATIONS.load(Ordering::SeqCst);
            COUNTING.with(|c| c.set(true));
            for k in 0..cut.len() + 5 {
                let q = plants.map(|p| p.position_rad());
                let cmd = ctrl.step(q, T);
                measured_rad.push(q);
                valve_ma.push(cmd.valve_ma);
                for j in 0..3 {
                    plants[j].step(cmd.valve_ma[j] + soil_like(j, k));
                }
            }
            // A fault path too.
            ctrl.step([f64::NAN; 3], T);
            COUNTING.with(|c| c.set(false));
            let after = ALLOCATIONS.load(Ordering::SeqCst);
            assert_eq!(
                after - before,
                0,
                "{kind} with {dob:?} DOB allocated in the tick"
            );
            // Learn for the next controller so the ILC path has a real prediction.
            let n = cut.len();
            let m = std::array::from_fn(|j| measured_rad[..n].iter().map(|q| q[j]).collect());
            let v = std::array::from_fn(|j| valve_ma[..n].iter().map(|u| u[j]).collect());
            ilc.update(&m, &v).unwrap();
        }
    }
}
