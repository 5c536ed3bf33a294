//! A bounded FIFO that admission control reserves space in before any work is done.
//!
//! A request first takes a [`Reservation`] (cheap, under one lock): when the queue is full the
//! request is refused before its body is decoded. The reservation is later filled with the
//! decoded job, or dropped (bad input), which frees the slot. Capacity counts reserved and
//! queued items together, so decoding never overfills the queue.

use std::collections::VecDeque;
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::time::{Duration, Instant};

/// Why a reservation was refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum Refused {
    #[error("the queue is full")]
    Full,
    #[error("the service is shutting down")]
    Closed,
}

struct State<T> {
    items: VecDeque<T>,
    reserved: usize,
    closed: bool,
}

pub struct JobQueue<T> {
    state: Mutex<State<T>>,
    changed: Condvar,
    capacity: usize,
}

impl<T> JobQueue<T> {
    pub fn new(capacity: usize) -> Arc<Self> {
        Arc::new(JobQueue {
            state: Mutex::new(State {
                items: VecDeque::new(),
                reserved: 0,
                closed: false,
            }),
            changed: Condvar::new(),
            capacity,
        })
    }

    // A panic while holding the lock cannot leave the state inconsistent (every update is a
    // single push/pop/add), so a poisoned lock is still usable.
    fn lock(&self) -> MutexGuard<'_, State<T>> {
        self.state.lock().unwrap_or_else(|e| e.into_inner())
    }

    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// Items waiting for a worker.
    pub fn depth(&self) -> usize {
        self.lock().items.len()
    }

    /// Items waiting plus slots reserved by requests still decoding.
    pub fn occupancy(&self) -> usize {
        let s = self.lock();
        s.items.len() + s.reserved
    }

    /// Reserves `slots` places, all or nothing.
    pub fn try_reserve(self: &Arc<Self>, slots: usize) -> Result<Reservation<T>, Refused> {
        let mut s = self.lock();
        if s.closed {
            return Err(Refused::Closed);
        }
        if s.items.len() + s.reserved + slots > self.capacity {
            return Err(Refused::Full);
        }
        s.reserved += slots;
        Ok(Reservation {
            queue: Arc::clone(self),
            slots,
        })
    }

    /// Stops new reservations. Reservations already held can still be filled, and workers keep
    /// popping until the queue is empty and nothing is reserved.
    pub fn close(&self) {
        self.lock().closed = true;
        self.changed.notify_all();
    }

    pub fn is_closed(&self) -> bool {
        self.lock().closed
    }

    /// Waits for the next batch: blocks until an item arrives, then gathers more until
    /// `max_items` are there or `max_wait` has passed since the first was seen. Returns `None`
    /// once the queue is closed and drained, which tells a worker to exit.
    pub fn pop_batch(&self, max_items: usize, max_wait: Duration) -> Option<Vec<T>> {
        let mut s = self.lock();
        while s.items.is_empty() {
            if s.closed && s.reserved == 0 {
                return None;
            }
            s = self.changed.wait(s).unwrap_or_else(|e| e.into_inner());
        }
        let gather_until = Instant::now() + max_wait;
        // Once closed, nothing new can arrive except reserved items, so stop gathering early.
        while s.items.len() < max_items && (!s.closed || s.reserved > 0) {
            let now = Instant::now();
            if now >= gather_until {
                break;
            }
            let (guard, _) = self
                .changed
                .wait_timeout(s, gather_until - now)
                .unwrap_or_else(|e| e.into_inner());
            s = guard;
        }
        let n = s.items.len().min(max_items);
        let batch: Vec<T> = s.items.drain(..n).collect();
        if !s.items.is_empty() {
            // Another worker can start on the rest right away.
            self.changed.notify_one();
        }
        Some(batch)
    }

    fn fill(&self, item: T) {
        let mut s = self.lock();
        s.reserved -= 1;
        s.items.push_back(item);
        drop(s);
        self.changed.notify_all();
    }

    fn release(&self, slots: usize) {
        if slots == 0 {
            return;
        }
        self.lock().reserved -= slots;
        self.changed.notify_all();
    }
}

/// Places held in the queue; unfilled places are released on drop.
pub struct Reservation<T> {
    queue: Arc<JobQueue<T>>,
    slots: usize,
}

impl<T> Reservation<T> {
    /// Puts one item in a reserved place. Pushing more items than reserved is a bug.
    pub fn push(&mut self, item: T) {
        assert!(self.slots > 0, "pushed more items than were reserved");
        self.slots -= 1;
        self.queue.fill(item);
    }

    pub fn remaining(&self) -> usize {
        self.slots
    }
}

impl<T> Drop for Reservation<T> {
    fn drop(&mut self) {
        self.queue.release(self.slots);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::thread;

    #[test]
    fn refuses_when_reserved_plus_queued_reach_capacity() {
        let q = JobQueue::<u32>::new(3);
        let mut a = q.try_reserve(2).unwrap();
        assert_eq!(q.try_reserve(2).err(), Some(Refused::Full));
        a.push(1);
        assert_eq!((q.depth(), q.occupancy()), (1, 2));
        drop(a); // releases the unfilled slot
        assert_eq!(q.occupancy(), 1);
        let _b = q.try_reserve(2).unwrap();
        q.close();
        assert_eq!(q.try_reserve(1).err(), Some(Refused::Closed));
    }

    #[test]
    fn batches_up_to_max_items_without_waiting_when_full() {
        let q = JobQueue::new(10);
        let mut r = q.try_reserve(5).unwrap();
        for i in 0..5 {
            r.push(i);
        }
        let t = Instant::now();
        assert_eq!(
            q.pop_batch(4, Duration::from_secs(5)).unwrap(),
            vec![0, 1, 2, 3]
        );
        assert!(t.elapsed() < Duration::from_secs(1));
        // One left and nothing reserved: waits max_wait, then returns the partial batch.
        drop(r);
        let t = Instant::now();
        assert_eq!(q.pop_batch(4, Duration::from_millis(30)).unwrap(), vec![4]);
        assert!(t.elapsed() >= Duration::from_millis(30));
    }

    #[test]
    fn gathers_items_arriving_within_max_wait() {
        let q = JobQueue::new(10);
        let mut r = q.try_reserve(3).unwrap();
        r.push(0);
        let q2 = Arc::clone(&q);
        let popper = thread::spawn(move || q2.pop_batch(3, Duration::from_secs(5)));
        thread::sleep(Duration::from_millis(20));
        r.push(1);
        r.push(2);
        assert_eq!(popper.join().unwrap().unwrap(), vec![0, 1, 2]);
    }

    #[test]
    fn close_drains_then_ends_workers() {
        let q = JobQueue::new(4);
        let mut r = q.try_reserve(2).unwrap();
        r.push(7);
        q.close();
        // A reservation taken before close is still accepted work.
        r.push(8);
        drop(r);
        assert_eq!(
            q.pop_batch(8, Duration::from_millis(10)).unwrap(),
            vec![7, 8]
        );
        assert_eq!(q.pop_batch(8, Duration::from_millis(10)), None);
    }
}
