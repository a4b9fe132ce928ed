//! Counting the allocator calls that code makes on one thread.
//!
//! The counter is `assert_no_alloc`'s `AllocDisabler` in warn mode: while a thread runs
//! inside `assert_no_alloc`, every allocation, free and reallocation it makes is
//! counted on that thread (and passed through to the system allocator); other threads
//! are never counted. A test binary installs it with [`counting_allocator!`]:
//!
//! ```text
//! test_support::counting_allocator!();
//!
//! #[test]
//! fn the_tick_allocates_nothing() {
//!     assert_eq!(test_support::alloc::calls_during(|| tick()), 0);
//! }
//! ```

use std::cell::Cell;
use std::sync::OnceLock;

pub use assert_no_alloc::AllocDisabler as CountingAllocator;

/// Makes [`CountingAllocator`] the global allocator of this test binary.
#[macro_export]
macro_rules! counting_allocator {
    () => {
        #[global_allocator]
        static COUNTING_ALLOCATOR: $crate::alloc::CountingAllocator =
            $crate::alloc::CountingAllocator;
    };
}

/// Runs `f` and returns the number of allocator calls (allocations, frees,
/// reallocations) it made on this thread; calls made by other threads meanwhile are not
/// counted.
///
/// Panics if the counting allocator is not this binary's global allocator (nothing
/// would be counted, and every "allocates nothing" assertion would pass), and when
/// nested in another `calls_during` on the same thread (the inner count would include
/// the warning that `assert_no_alloc` prints, itself counted by the outer one).
pub fn calls_during(f: impl FnOnce()) -> u64 {
    thread_local! {
        static COUNTING: Cell<bool> = const { Cell::new(false) };
    }
    assert!(
        installed(),
        "the counting allocator is not the global allocator of this test binary: \
         add `test_support::counting_allocator!();` to it"
    );
    assert!(
        !COUNTING.replace(true),
        "calls_during does not nest: count the outer closure only"
    );
    struct Done;
    impl Drop for Done {
        fn drop(&mut self) {
            COUNTING.set(false);
        }
    }
    let _done = Done;
    count(f)
}

fn count(f: impl FnOnce()) -> u64 {
    let before = assert_no_alloc::violation_count();
    assert_no_alloc::assert_no_alloc(f);
    u64::from(assert_no_alloc::violation_count().wrapping_sub(before))
}

/// Whether a box made and dropped while counting is counted (checked once).
fn installed() -> bool {
    static INSTALLED: OnceLock<bool> = OnceLock::new();
    *INSTALLED.get_or_init(|| count(|| drop(std::hint::black_box(Box::new(0_u64)))) > 0)
}
