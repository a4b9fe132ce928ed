//! Bounded lock-free single-producer single-consumer queues between the realtime
//! thread and the rest of the service: prepared plans in, telemetry and used plans
//! out, recorded frames to the candump writer.
//!
//! A thin typed wrapper over `crossbeam_queue::ArrayQueue` (a bounded lock-free ring,
//! allocated once at creation): the [`Producer`] and [`Consumer`] halves are not
//! `Clone`, so each queue has exactly one of each. `try_push` and `pop` never block,
//! lock or allocate. A producer that must never block (telemetry) uses
//! [`Producer::push_or_count`]: when the ring is full the item is dropped and counted.

use std::fmt;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};

use crossbeam_queue::ArrayQueue;

struct Shared<T> {
    queue: ArrayQueue<T>,
    dropped: AtomicU64,
}

/// The sending half of a bounded SPSC queue.
pub struct Producer<T> {
    shared: Arc<Shared<T>>,
}

/// The receiving half of a bounded SPSC queue.
pub struct Consumer<T> {
    shared: Arc<Shared<T>>,
}

/// A bounded SPSC queue of `capacity` items (at least 1).
pub fn channel<T>(capacity: usize) -> (Producer<T>, Consumer<T>) {
    let shared = Arc::new(Shared {
        queue: ArrayQueue::new(capacity.max(1)),
        dropped: AtomicU64::new(0),
    });
    (
        Producer {
            shared: Arc::clone(&shared),
        },
        Consumer { shared },
    )
}

impl<T> Producer<T> {
    /// Queues `item`, or hands it back when the queue is full.
    pub fn try_push(&mut self, item: T) -> Result<(), T> {
        self.shared.queue.push(item)
    }

    /// Queues `item`; when the queue is full the item is dropped and counted. Returns
    /// whether it was queued. Only for items whose drop does not free memory (the
    /// realtime thread calls this).
    pub fn push_or_count(&mut self, item: T) -> bool {
        match self.shared.queue.push(item) {
            Ok(()) => true,
            Err(_) => {
                self.shared.dropped.fetch_add(1, Ordering::Relaxed);
                false
            }
        }
    }

    /// Items dropped because the queue was full.
    pub fn dropped(&self) -> u64 {
        self.shared.dropped.load(Ordering::Relaxed)
    }

    /// Items waiting.
    pub fn len(&self) -> usize {
        self.shared.queue.len()
    }

    /// Whether nothing is waiting.
    pub fn is_empty(&self) -> bool {
        self.shared.queue.is_empty()
    }

    /// Whether the consumer is gone.
    pub fn is_disconnected(&self) -> bool {
        Arc::strong_count(&self.shared) < 2
    }
}

impl<T> Consumer<T> {
    /// The next item, `None` when the queue is empty.
    pub fn pop(&mut self) -> Option<T> {
        self.shared.queue.pop()
    }

    /// Items the producer dropped because the queue was full.
    pub fn dropped(&self) -> u64 {
        self.shared.dropped.load(Ordering::Relaxed)
    }

    /// Items waiting.
    pub fn len(&self) -> usize {
        self.shared.queue.len()
    }

    /// Whether nothing is waiting.
    pub fn is_empty(&self) -> bool {
        self.shared.queue.is_empty()
    }

    /// The queue's capacity.
    pub fn capacity(&self) -> usize {
        self.shared.queue.capacity()
    }

    /// Whether the producer is gone.
    pub fn is_disconnected(&self) -> bool {
        Arc::strong_count(&self.shared) < 2
    }
}

fn debug_queue<T>(f: &mut fmt::Formatter<'_>, name: &str, shared: &Shared<T>) -> fmt::Result {
    f.debug_struct(name)
        .field("len", &shared.queue.len())
        .field("capacity", &shared.queue.capacity())
        .field("dropped", &shared.dropped.load(Ordering::Relaxed))
        .finish()
}

impl<T> fmt::Debug for Producer<T> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        debug_queue(f, "Producer", &self.shared)
    }
}

impl<T> fmt::Debug for Consumer<T> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        debug_queue(f, "Consumer", &self.shared)
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]

    use super::*;

    #[test]
    fn bounded_and_counts_drops() {
        let (mut tx, mut rx) = channel(2);
        assert!(tx.push_or_count(1));
        assert!(tx.push_or_count(2));
        assert!(!tx.push_or_count(3));
        assert_eq!(tx.try_push(4), Err(4));
        assert_eq!(rx.dropped(), 1);
        assert_eq!(rx.pop(), Some(1));
        assert_eq!(rx.pop(), Some(2));
        assert_eq!(rx.pop(), None);
        drop(tx);
        assert!(rx.is_disconnected());
    }
}
