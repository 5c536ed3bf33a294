//! A bounded queue, earliest deadline first, that admission control reserves space in before
//! any frame is decoded.
//!
//! A request first takes a [`Reservation`] (cheap, under one lock): when the queue is full the
//! request is refused before its frame is decoded. The reservation is later filled with the
//! decoded job, or dropped (bad input), which frees the slot. Capacity counts reserved and
//! queued items together, so decoding never overfills the queue.
//!
//! Items leave in deadline order (ties in arrival order): under load, work whose deadline is
//! near goes first, and work with slack waits without missing its own. An item may be placed
//! earlier than its deadline (see [`Queued::place`]): a vehicle's frame that replaced an older
//! one keeps the older one's place.

use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::time::{Duration, Instant};

/// What the queue needs to know of an item.
pub trait Queued {
    fn deadline(&self) -> Instant;
    /// Where it stands in the queue: its deadline, unless it took over an earlier place.
    fn place(&self) -> Instant {
        self.deadline()
    }
    /// When it entered the queue: the batch gather window starts at the oldest item's.
    fn enqueued(&self) -> Instant;
    /// When admission expects it answered at the latest: a later request may join its batch
    /// only if that batch still finishes by then.
    fn promised(&self) -> Option<Instant> {
        None
    }
}

/// Why a reservation was refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum Refused {
    #[error("the queue is full")]
    Full,
    #[error("the service is shutting down")]
    Closed,
}

struct State<T> {
    /// Sorted by place (the deadline, or an earlier place taken over).
    items: Vec<T>,
    reserved: usize,
    closed: bool,
}

pub struct JobQueue<T> {
    state: Mutex<State<T>>,
    changed: Condvar,
    capacity: usize,
    /// Kept equal to the occupancy (queued + reserved) on every change.
    gauge: Option<prometheus::IntGauge>,
}

impl<T> JobQueue<T> {
    #[cfg(test)]
    pub fn new(capacity: usize) -> Arc<Self> {
        Self::with_gauge(capacity, None)
    }

    /// A queue that keeps `gauge` at its occupancy.
    pub fn with_gauge(capacity: usize, gauge: Option<prometheus::IntGauge>) -> Arc<Self> {
        Arc::new(JobQueue {
            state: Mutex::new(State {
                items: Vec::new(),
                reserved: 0,
                closed: false,
            }),
            changed: Condvar::new(),
            capacity,
            gauge,
        })
    }

    fn publish(&self, s: &State<T>) {
        if let Some(g) = &self.gauge {
            g.set((s.items.len() + s.reserved) as i64);
        }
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
        self.publish(&s);
        Ok(Reservation {
            queue: Arc::clone(self),
            slots,
            promised: None,
        })
    }

    /// Takes out the first queued item `matches`, if one is still queued (not yet popped by a
    /// worker): the caller then owns it and answers it.
    pub fn remove_where(&self, matches: impl Fn(&T) -> bool) -> Option<T> {
        let mut s = self.lock();
        let at = s.items.iter().position(matches)?;
        let item = s.items.remove(at);
        self.publish(&s);
        Some(item)
    }

    /// Takes every queued item out (reserved places stay reserved).
    pub fn drain(&self) -> Vec<T> {
        let mut s = self.lock();
        let items = std::mem::take(&mut s.items);
        self.publish(&s);
        items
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

    fn release(&self, slots: usize) {
        if slots == 0 {
            return;
        }
        let mut s = self.lock();
        s.reserved -= slots;
        self.publish(&s);
        drop(s);
        self.changed.notify_all();
    }
}

impl<T: Queued> JobQueue<T> {
    /// Waits for the next batch: blocks until an item arrives, then gathers more until
    /// `max_items` are there or the gather window closes: `max_wait` after the oldest item
    /// arrived, and never later than the earliest deadline (or answer time admission promised)
    /// minus `cost(n)`, the time a batch of `n` is expected to take (so waiting for company
    /// cannot make an item late). Returns the items with the earliest deadlines, as many as
    /// finish by what was promised to them (at least one), or `None` once the queue is closed
    /// and drained, which tells a worker to exit.
    ///
    /// (Items leave in place order: their deadline, or the earlier place they took over.)
    pub fn pop_batch(
        &self,
        max_items: usize,
        max_wait: Duration,
        cost: impl Fn(usize) -> Duration,
    ) -> Option<Vec<T>> {
        let mut s = self.lock();
        loop {
            while s.items.is_empty() {
                if s.closed && s.reserved == 0 {
                    return None;
                }
                s = self.changed.wait(s).unwrap_or_else(|e| e.into_inner());
            }
            // Once closed, nothing new can arrive except reserved items: no gathering.
            if s.items.len() >= max_items || (s.closed && s.reserved == 0) {
                break;
            }
            let oldest = s.items.iter().map(Queued::enqueued).min();
            let until = oldest.map(|oldest| {
                let earliest = s.items.iter().map(due).min();
                let budget = earliest.and_then(|d| d.checked_sub(cost(s.items.len() + 1)));
                (oldest + max_wait).min(budget.unwrap_or(oldest))
            });
            let now = Instant::now();
            match until {
                Some(until) if now < until => {
                    let (guard, _) = self
                        .changed
                        .wait_timeout(s, until - now)
                        .unwrap_or_else(|e| e.into_inner());
                    // Another worker may have taken everything meanwhile: start over.
                    s = guard;
                }
                _ => break,
            }
        }
        let n = within_promises(
            &s.items[..s.items.len().min(max_items)],
            &cost,
            Instant::now(),
        );
        let batch: Vec<T> = s.items.drain(..n).collect();
        self.publish(&s);
        if !s.items.is_empty() {
            // Another worker can start on the rest right away.
            self.changed.notify_one();
        }
        Some(batch)
    }

    /// Inserts in place order, after items with the same place.
    fn insert(items: &mut Vec<T>, item: T) {
        let at = items.partition_point(|queued| queued.place() <= item.place());
        items.insert(at, item);
    }

    fn fill(&self, item: T) {
        let mut s = self.lock();
        s.reserved -= 1;
        Self::insert(&mut s.items, item);
        self.publish(&s);
        drop(s);
        self.changed.notify_all();
    }
}

/// When an item must be answered by: its deadline, or earlier what admission promised it.
fn due<T: Queued>(item: &T) -> Instant {
    item.promised()
        .map_or(item.deadline(), |p| p.min(item.deadline()))
}

/// How many of `items` (in queue order) to run together: the first, then each next one while
/// the batch with it still finishes (at `cost` of the batch) by what was promised to the items
/// already in it. Where a batch costs the sum of its items, putting a later item in only
/// delays the ones before it (even one already late: more so); it runs in the next batch
/// instead. The items of one request (one promise, next to each other in the queue) stay
/// together: it is answered when its last item is.
fn within_promises<T: Queued>(
    items: &[T],
    cost: impl Fn(usize) -> Duration,
    now: Instant,
) -> usize {
    // The earliest promise among the items taken so far, and the last one's own.
    let mut earliest: Option<Instant> = None;
    let mut previous: Option<Instant> = None;
    for (n, item) in items.iter().enumerate() {
        let own = item.promised();
        let same_request = own.is_some() && own == previous;
        if let Some(by) = earliest.filter(|_| !same_request) {
            if now.checked_add(cost(n + 1)).is_none_or(|t| t > by) {
                return n;
            }
        }
        earliest = earliest.into_iter().chain(own).min();
        previous = own;
    }
    items.len()
}

/// Places held in the queue; unfilled places are released on drop.
pub struct Reservation<T> {
    queue: Arc<JobQueue<T>>,
    slots: usize,
    /// When admission expects the reserved items answered at the latest.
    pub promised: Option<Instant>,
}

impl<T: Queued> Reservation<T> {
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

    /// A test item: its number, deadline and arrival.
    #[derive(Debug, Clone, Copy, PartialEq)]
    struct It(u32, Instant, Instant);

    impl Queued for It {
        fn deadline(&self) -> Instant {
            self.1
        }
        fn enqueued(&self) -> Instant {
            self.2
        }
    }

    /// An item admission promised an answer by some time.
    #[derive(Debug, Clone, Copy, PartialEq)]
    struct Promised(u32, Instant, Option<Instant>);

    impl Queued for Promised {
        fn deadline(&self) -> Instant {
            self.1
        }
        fn enqueued(&self) -> Instant {
            self.1 - Duration::from_secs(60)
        }
        fn promised(&self) -> Option<Instant> {
            self.2
        }
    }

    #[test]
    fn a_batch_takes_in_only_what_keeps_the_promises_in_it() {
        let now = Instant::now();
        let ms = Duration::from_millis;
        let per_item = |n: usize| ms(100) * n as u32;
        let q = JobQueue::new(8);
        let mut r = q.try_reserve(4).unwrap();
        // Deadlines a minute out; 1 was promised an answer in 250 ms, 3 in 10 s.
        let due = now + Duration::from_secs(60);
        r.push(Promised(1, due, Some(now + ms(250))));
        r.push(Promised(2, due + ms(1), None));
        r.push(Promised(
            3,
            due + ms(2),
            Some(now + Duration::from_secs(10)),
        ));
        r.push(Promised(4, due + ms(3), None));
        let numbers = |b: Vec<Promised>| b.into_iter().map(|p| p.0).collect::<Vec<_>>();
        // A batch of 2 (200 ms) still answers 1 in time, a batch of 3 (300 ms) would not.
        assert_eq!(
            numbers(q.pop_batch(8, Duration::ZERO, per_item).unwrap()),
            [1, 2]
        );
        // The rest keep within 3's 10 s.
        assert_eq!(
            numbers(q.pop_batch(8, Duration::ZERO, per_item).unwrap()),
            [3, 4]
        );
        // An item past its promise still runs, alone: a later one would only make it later.
        let mut r = q.try_reserve(2).unwrap();
        r.push(Promised(5, due, Some(now)));
        r.push(Promised(6, due + ms(1), None));
        let pop = || numbers(q.pop_batch(8, Duration::ZERO, per_item).unwrap());
        assert_eq!(pop(), [5]);
        assert_eq!(pop(), [6]);
        // The items of one request (one promise) stay together even where the promise only
        // covers the first (150 ms); another request's item joins only while the promise is
        // kept (350 ms: three items keep it, four do not).
        for (promise_ms, four) in [(150, false), (350, true)] {
            let mut r = q.try_reserve(4).unwrap();
            let promise = Some(now + ms(promise_ms));
            for n in 7..=9 {
                r.push(Promised(n, due, promise));
            }
            if four {
                r.push(Promised(10, due + ms(1), None));
            }
            drop(r);
            assert_eq!(pop(), [7, 8, 9]);
            if four {
                assert_eq!(pop(), [10]);
            }
        }
    }

    /// Item `n`, due in `due_s` seconds, arriving now.
    fn it(n: u32, due_s: u64) -> It {
        let now = Instant::now();
        It(n, now + Duration::from_secs(due_s), now)
    }

    fn ids(items: Vec<It>) -> Vec<u32> {
        items.into_iter().map(|i| i.0).collect()
    }

    const FREE: fn(usize) -> Duration = |_| Duration::ZERO;

    /// An item placed before its deadline goes ahead of items due earlier than it.
    #[derive(Debug)]
    struct Placed(u32, Instant, Instant);

    impl Queued for Placed {
        fn deadline(&self) -> Instant {
            self.1
        }
        fn place(&self) -> Instant {
            self.2
        }
        fn enqueued(&self) -> Instant {
            self.2
        }
    }

    #[test]
    fn an_item_stands_at_its_place_not_its_deadline() {
        let now = Instant::now();
        let q = JobQueue::new(4);
        let mut r = q.try_reserve(3).unwrap();
        r.push(Placed(
            1,
            now + Duration::from_secs(5),
            now + Duration::from_secs(5),
        ));
        r.push(Placed(
            2,
            now + Duration::from_secs(9),
            now + Duration::from_secs(1),
        ));
        r.push(Placed(
            3,
            now + Duration::from_secs(7),
            now + Duration::from_secs(7),
        ));
        let order: Vec<u32> = q
            .pop_batch(3, Duration::ZERO, FREE)
            .unwrap()
            .iter()
            .map(|p| p.0)
            .collect();
        assert_eq!(order, [2, 1, 3]);
    }

    #[test]
    fn refuses_when_reserved_plus_queued_reach_capacity() {
        let q = JobQueue::<It>::new(3);
        let mut a = q.try_reserve(2).unwrap();
        assert_eq!(q.try_reserve(2).err(), Some(Refused::Full));
        a.push(it(1, 10));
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
            r.push(it(i, 10));
        }
        let t = Instant::now();
        assert_eq!(
            ids(q.pop_batch(4, Duration::from_secs(5), FREE).unwrap()),
            vec![0, 1, 2, 3]
        );
        assert!(t.elapsed() < Duration::from_secs(1));
        // One left and nothing reserved: waits out max_wait from its arrival, then returns
        // the partial batch.
        drop(r);
        let t = Instant::now();
        let rest = q.pop_batch(4, Duration::from_millis(30), FREE).unwrap();
        assert_eq!(ids(rest), vec![4]);
        assert!(t.elapsed() < Duration::from_secs(5));
    }

    #[test]
    fn earliest_deadline_leaves_first() {
        let q = JobQueue::new(10);
        let mut r = q.try_reserve(4).unwrap();
        for (n, due) in [(0, 30), (1, 10), (2, 20), (3, 10)] {
            r.push(it(n, due));
        }
        // Equal deadlines keep their arrival order.
        let batch = q.pop_batch(3, Duration::ZERO, FREE).unwrap();
        assert_eq!(ids(batch), vec![1, 3, 2]);
    }

    #[test]
    fn the_gather_window_starts_at_the_oldest_arrival() {
        let q = JobQueue::new(10);
        let mut r = q.try_reserve(2).unwrap();
        // Arrived a minute ago: its window has long closed, so no waiting for company.
        let long_ago = Instant::now() - Duration::from_secs(60);
        r.push(It(0, Instant::now() + Duration::from_secs(600), long_ago));
        let batch = q.pop_batch(4, Duration::from_secs(30), FREE).unwrap();
        assert_eq!(ids(batch), vec![0]);
    }

    #[test]
    fn gathering_never_outlasts_an_items_budget() {
        let q = JobQueue::new(10);
        let mut r = q.try_reserve(2).unwrap();
        // Due in 2 s, a batch takes 2 s: no time to wait for company, however long max_wait.
        r.push(it(0, 2));
        let cost = |_| Duration::from_secs(2);
        let batch = q.pop_batch(4, Duration::from_secs(600), cost).unwrap();
        assert_eq!(ids(batch), vec![0]);
    }

    #[test]
    fn gathers_items_arriving_within_max_wait() {
        let q = JobQueue::new(10);
        let mut r = q.try_reserve(3).unwrap();
        r.push(it(0, 600));
        let q2 = Arc::clone(&q);
        let popper = thread::spawn(move || q2.pop_batch(3, Duration::from_secs(300), FREE));
        thread::sleep(Duration::from_millis(20));
        r.push(it(1, 600));
        r.push(it(2, 600));
        assert_eq!(ids(popper.join().unwrap().unwrap()), vec![0, 1, 2]);
    }

    #[test]
    fn close_drains_then_ends_workers() {
        let q = JobQueue::new(4);
        let mut r = q.try_reserve(2).unwrap();
        r.push(it(7, 10));
        q.close();
        // A reservation taken before close is still accepted work.
        r.push(it(8, 10));
        drop(r);
        let batch = q.pop_batch(8, Duration::from_millis(10), FREE).unwrap();
        assert_eq!(ids(batch), vec![7, 8]);
        assert_eq!(q.pop_batch(8, Duration::from_millis(10), FREE), None);
    }
}
