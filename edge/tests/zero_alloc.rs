//! The control tick allocates nothing: a counting global allocator over 10 000+ ticks.
#![allow(unsafe_code)] // a GlobalAlloc wrapper is unsafe by definition; it only counts.
#![allow(missing_docs)]

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::atomic::{AtomicU64, Ordering};

use bilat_edge::collect::gravity;
use bilat_edge::controller::{BilateralConfig, BilateralController};
use bilat_sim::cell::Cell as _;
use bilat_sim::omx;
use bilat_sim::sponge::SpongeTwistingCell;

struct Counting;

static ALLOCATIONS: AtomicU64 = AtomicU64::new(0);

thread_local! {
    /// Whether this thread's allocations are counted: only the test's own, not those of the
    /// test harness's other threads (which made the count flaky: 4 in one run of 20 000 ticks).
    static COUNTED: Cell<bool> = const { Cell::new(false) };
}

// SAFETY: forwards to the system allocator unchanged.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if COUNTED.try_with(Cell::get).unwrap_or(false) {
            ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        }
        // SAFETY: same contract as the caller's.
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: same contract as the caller's.
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

#[test]
fn controller_tick_and_gravity_model_do_not_allocate() {
    COUNTED.with(|c| c.set(true));
    let mut c = BilateralController::new(
        &BilateralConfig::default(),
        &omx::NOMINAL_INERTIA_KG_M2,
        omx::VISCOUS_FRICTION_NM_S,
    )
    .expect("default config is valid");
    let mut ql = [0.1, 0.2, 0.3, -0.4, 2.0];
    let qf = [0.1, 0.25, 0.3, -0.4, 2.1];
    let before = ALLOCATIONS.load(Ordering::Relaxed);
    let mut sum = 0.0;
    for i in 0..20_000 {
        ql[0] = (f64::from(i) * 1e-3).sin();
        let gl = gravity(&ql);
        let gf = gravity(&qf);
        let out = c.tick(&ql, &qf, &gl, &gf);
        sum += out.follower[0];
    }
    let after = ALLOCATIONS.load(Ordering::Relaxed);
    assert!(sum.is_finite());
    assert_eq!(after - before, 0, "allocations during 20 000 ticks");

    // The bimanual robot: one controller over its 14 joints per role (28 in all) and the
    // ALPHA-α gravity model of both arms (same test: the allocation counter is global).
    let cell = SpongeTwistingCell::new(1);
    let mut c = BilateralController::new(
        &BilateralConfig::default(),
        &cell.nominal_inertia_kg_m2(),
        cell.viscous_friction_nm_s(),
    )
    .expect("default config is valid");
    let mut ql = [0.1; 14];
    let qf = [0.12; 14];
    let (mut gl, mut gf) = ([0.0; 14], [0.0; 14]);
    let before = ALLOCATIONS.load(Ordering::Relaxed);
    for i in 0..20_000 {
        ql[1] = (f64::from(i) * 1e-3).sin();
        cell.gravity_model_nm(&ql, &mut gl);
        cell.gravity_model_nm(&qf, &mut gf);
        let out = c.tick(&ql, &qf, &gl, &gf);
        sum += out.follower[13];
    }
    let after = ALLOCATIONS.load(Ordering::Relaxed);
    assert!(sum.is_finite());
    assert_eq!(
        after - before,
        0,
        "allocations during 20 000 bimanual ticks"
    );
}
