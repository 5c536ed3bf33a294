//! The memory stream state takes for 100 000 distinct vehicles (the default cap), measured by
//! counting the heap bytes this test binary holds: under the bound BENCHMARKS.md states.

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicIsize, Ordering};
use std::sync::Arc;
use std::time::Duration;

use lkalert::server::engine::JobError;
use lkalert::server::metrics::Metrics;
use lkalert::server::streams::{Smoothing, StreamFrame, Streams, Withdraw};

struct Counting;

static LIVE: AtomicIsize = AtomicIsize::new(0);

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        LIVE.fetch_add(layout.size() as isize, Ordering::SeqCst);
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        LIVE.fetch_sub(layout.size() as isize, Ordering::SeqCst);
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        LIVE.fetch_add(new_size as isize - layout.size() as isize, Ordering::SeqCst);
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static ALLOCATOR: Counting = Counting;

struct NothingQueued;

impl Withdraw for NothingQueued {
    fn withdraw(&self, _: u64, _: JobError) -> Option<std::time::Instant> {
        None
    }
}

/// The bound BENCHMARKS.md ("Streams") states for 100 000 vehicles.
const BOUND_BYTES: isize = 64 << 20;

#[test]
fn state_for_100k_vehicles_stays_under_the_stated_bound() {
    let vehicles = 100_000;
    let metrics = Arc::new(Metrics::new(8));
    let smoothing = Smoothing {
        window_s: 60.0,
        on: 0.5,
        off: 0.4,
    };
    let before = LIVE.load(Ordering::SeqCst);
    let streams = Arc::new(Streams::new(
        smoothing,
        vehicles,
        Duration::from_secs(3600),
        metrics,
    ));
    // The worst case: the longest ids (128 characters) and every vehicle's window full.
    for v in 0..vehicles {
        let id = format!("{v:0>128}");
        for k in 0..20 {
            let frame = StreamFrame {
                vehicle: id.clone(),
                timestamp: k as f64 * 0.5,
                request_id: uuid::Uuid::new_v4(),
            };
            let ((), ticket) = streams.enter(frame, &NothingQueued, |_, _| ()).unwrap();
            ticket.answered(0.5);
        }
    }
    assert_eq!(streams.len(), vehicles);
    let held = LIVE.load(Ordering::SeqCst) - before;
    println!(
        "stream state for {vehicles} vehicles: {:.1} MiB ({} B per vehicle)",
        held as f64 / (1 << 20) as f64,
        held / vehicles as isize
    );
    assert!(held < BOUND_BYTES, "{held} bytes");
    // One more vehicle at the cap evicts the least recently seen: the state does not grow.
    let frame = StreamFrame {
        vehicle: "one-more".into(),
        timestamp: 0.0,
        request_id: uuid::Uuid::new_v4(),
    };
    drop(streams.enter(frame, &NothingQueued, |_, _| ()).unwrap());
    assert!(streams.len() <= vehicles);
}
