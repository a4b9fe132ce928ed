//! The counting allocator counts: what the watched thread allocates and frees is seen,
//! what another thread does meanwhile is not.
#![allow(clippy::unwrap_used)]

use std::hint::black_box;
use std::sync::{Arc, Barrier};

use test_support::alloc::calls_during;

test_support::counting_allocator!();

#[test]
fn an_allocation_and_its_free_on_this_thread_are_counted() {
    assert_eq!(calls_during(|| drop(black_box(vec![1_u8, 2, 3]))), 2);
    let mut v: Vec<u8> = Vec::with_capacity(1);
    assert!(calls_during(|| v.reserve(1000)) >= 1, "a reallocation");
    assert_eq!(calls_during(|| v.push(black_box(1))), 0);
    assert_eq!(calls_during(|| {}), 0);
}

#[test]
#[should_panic(expected = "does not nest")]
fn counts_do_not_nest() {
    calls_during(|| {
        calls_during(|| {});
    });
}

#[test]
fn another_threads_allocations_are_not_counted() {
    // The other thread allocates between the two barriers, while this thread is
    // counting; waiting on a barrier allocates nothing.
    let barrier = Arc::new(Barrier::new(2));
    let other = std::thread::spawn({
        let barrier = Arc::clone(&barrier);
        move || {
            barrier.wait();
            let own = calls_during(|| drop(black_box(vec![0_u8; 4096])));
            barrier.wait();
            own
        }
    });
    let here = calls_during(|| {
        barrier.wait();
        barrier.wait();
    });
    let there = other.join().unwrap();
    assert_eq!(there, 2, "the other thread counts its own calls");
    assert_eq!(here, 0, "but this thread does not count them");
}
