//! A bounded queue, earliest deadline first, that admission control reserves space in before
//! any frame is decoded.
//!
//! A request first takes a [`Reservation`] (cheap, under one lock): when the queue is full the
//! request is refused before its frame is decoded. The reservation is later filled with the
//! decoded job, or dropped (bad input), which frees the slot. Capacity counts reserved and
//! queued items together, so decoding never overfills the queue.
//!
//! A dead item (its deadline passed, or nobody waits for it any more: [`Queued::is_dead`]) is
//! taken out under the lock by every operation that reads or changes the queue, and handed to
//! the queue's undertaker to be answered: it holds no place and counts in no backlog from the
//! first look after its death, instead of until a worker pops it.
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
    /// Whether it is no longer worth a place at `now`: its deadline passed, or nobody waits
    /// for its answer.
    fn is_dead(&self, _now: Instant) -> bool {
        false
    }
}

/// What is done with the dead items taken out of the queue (answered, counted).
pub type Undertaker<T> = Box<dyn Fn(T) + Send + Sync>;

/// Why a reservation was refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum Refused {
    #[error("the queue is full")]
    Full,
    #[error("the service is shutting down")]
    Closed,
}

/// Why [`JobQueue::try_reserve_with`] refused: the queue, or the caller's decision.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum RefusedWith<E> {
    Queue(Refused),
    Decided(E),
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
    undertaker: Option<Undertaker<T>>,
}

impl<T> JobQueue<T> {
    #[cfg(test)]
    pub fn new(capacity: usize) -> Arc<Self> {
        Self::with_hooks(capacity, None, None)
    }

    /// A queue that keeps `gauge` at its occupancy and hands dead items to `undertaker`
    /// (without one they are dropped).
    pub fn with_hooks(
        capacity: usize,
        gauge: Option<prometheus::IntGauge>,
        undertaker: Option<Undertaker<T>>,
    ) -> Arc<Self> {
        Arc::new(JobQueue {
            state: Mutex::new(State {
                items: Vec::new(),
                reserved: 0,
                closed: false,
            }),
            changed: Condvar::new(),
            capacity,
            gauge,
            undertaker,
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

    fn bury(&self, dead: Vec<T>) {
        match &self.undertaker {
            Some(undertaker) => dead.into_iter().for_each(undertaker),
            None => drop(dead),
        }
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
    /// The lock, with the dead items already taken out (see the module notes); they are in
    /// the guard's `dead` until it is dropped, then handed to the undertaker.
    fn live(&self) -> Live<'_, T> {
        let mut state = self.lock();
        let dead = take_dead(&mut state.items, Instant::now());
        if !dead.is_empty() {
            self.publish(&state);
        }
        Live {
            queue: self,
            state: Some(state),
            dead,
        }
    }

    /// Items waiting for a worker.
    pub fn depth(&self) -> usize {
        self.live().items.len()
    }

    /// Items waiting plus slots reserved by requests still decoding.
    pub fn occupancy(&self) -> usize {
        let s = self.live();
        s.items.len() + s.reserved
    }

    /// Reserves `slots` places, all or nothing, whatever the backlog.
    #[cfg(test)]
    pub fn try_reserve(self: &Arc<Self>, slots: usize) -> Result<Reservation<T>, Refused> {
        let admit = |_| Ok::<_, std::convert::Infallible>(None);
        self.try_reserve_with(slots, admit).map_err(|e| match e {
            RefusedWith::Queue(e) => e,
            RefusedWith::Decided(never) => match never {},
        })
    }

    /// Reserves `slots` places if `decide`, given the occupancy (queued and reserved items,
    /// the dead left out), admits them, and returns the reservation with the answer time
    /// `decide` promised. Deciding and reserving are one step under the queue's lock, so
    /// requests arriving together are each decided on a backlog that holds the ones decided
    /// before (read apart, they would all see the same backlog and all be admitted).
    pub fn try_reserve_with<E>(
        self: &Arc<Self>,
        slots: usize,
        decide: impl FnOnce(usize) -> Result<Option<Instant>, E>,
    ) -> Result<Reservation<T>, RefusedWith<E>> {
        let mut s = self.live();
        if s.closed {
            return Err(RefusedWith::Queue(Refused::Closed));
        }
        let occupancy = s.items.len() + s.reserved;
        let promised = decide(occupancy).map_err(RefusedWith::Decided)?;
        if occupancy + slots > self.capacity {
            return Err(RefusedWith::Queue(Refused::Full));
        }
        s.reserved += slots;
        self.publish(&s);
        Ok(Reservation {
            queue: Arc::clone(self),
            slots,
            promised,
        })
    }

    /// Waits for the next batch: blocks until an item arrives, then gathers more until
    /// `max_items` are there or the gather window closes: `max_wait` after the oldest item
    /// arrived, and never later than the earliest deadline (or answer time admission promised)
    /// minus `cost(n)`, the time a batch of `n` is expected to take (so waiting for company
    /// cannot make an item late). Returns the items with the earliest places, as many as break
    /// no commitment the batch keeps without them (at least one: see [`within_promises`]), or `None` once the queue is closed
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
            // The dead (some may have died while we waited) are answered outside the lock, then
            // everything is looked at afresh.
            let dead = take_dead(&mut s.items, Instant::now());
            if !dead.is_empty() {
                self.publish(&s);
                drop(s);
                self.bury(dead);
                s = self.lock();
                continue;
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

/// Takes the dead items out of `items`, keeping the order of the rest.
fn take_dead<T: Queued>(items: &mut Vec<T>, now: Instant) -> Vec<T> {
    if !items.iter().any(|item| item.is_dead(now)) {
        return Vec::new();
    }
    let (dead, live) = std::mem::take(items)
        .into_iter()
        .partition(|item| item.is_dead(now));
    *items = live;
    dead
}

/// The queue's lock, holding the dead items taken out under it until it is released: the
/// undertaker answers them after, so it never runs under the lock.
struct Live<'a, T: Queued> {
    queue: &'a JobQueue<T>,
    state: Option<MutexGuard<'a, State<T>>>,
    dead: Vec<T>,
}

impl<T: Queued> std::ops::Deref for Live<'_, T> {
    type Target = State<T>;
    fn deref(&self) -> &State<T> {
        self.state.as_ref().expect("held until drop")
    }
}

impl<T: Queued> std::ops::DerefMut for Live<'_, T> {
    fn deref_mut(&mut self) -> &mut State<T> {
        self.state.as_mut().expect("held until drop")
    }
}

impl<T: Queued> Drop for Live<'_, T> {
    fn drop(&mut self) {
        drop(self.state.take());
        self.queue.bury(std::mem::take(&mut self.dead));
    }
}

/// When an item must be answered by: its deadline, or earlier what admission promised it.
fn due<T: Queued>(item: &T) -> Instant {
    item.promised()
        .map_or(item.deadline(), |p| p.min(item.deadline()))
}

/// How many of `items` (in queue order) to run together: the first, then each next one (a
/// joiner) while it breaks no commitment the batch without it still keeps.
///
/// Each item in a batch has two commitments: what admission promised it (soft: the answer is
/// expected by then) and its deadline (hard: after it, the answer is worth nothing). A joiner
/// delays every item in the batch by `cost(n + 1) - cost(n)` (the per-item part); running in
/// the next batch instead, it (and everything behind it) waits `cost(n) + cost(1)`, so joining
/// saves `cost(n) + cost(1) - cost(n + 1)`: the fixed part of a batch.
///
/// - A commitment the batch keeps without the joiner must be kept with it: a joiner never
///   breaks a promise (or a deadline) that can still be kept.
/// - A commitment already broken without the joiner cannot be broken again; the joiner only
///   makes that item later. Refusing every joiner then (as when the first late item closed
///   the batch) shrinks batches to one item exactly under overload, paying the fixed part
///   once per item and making everything behind later still. So a joiner is taken when it
///   saves time (a fixed part), and the late item's deadline, if it can still be kept, is
///   kept by the first rule. Where a batch costs the sum of its items (no fixed part) joining
///   saves nothing and only delays the late item: the joiner runs in the next batch.
///
/// The items of one request (one promise, next to each other in the queue) stay together: it
/// is answered when its last item is.
fn within_promises<T: Queued>(
    items: &[T],
    cost: impl Fn(usize) -> Duration,
    now: Instant,
) -> usize {
    let finish = |n: usize| now.checked_add(cost(n));
    let kept = |at: Option<Instant>, by: Instant| at.is_some_and(|at| at <= by);
    for n in 1..items.len() {
        let own = items[n].promised();
        if own.is_some() && own == items[n - 1].promised() {
            continue; // the same request
        }
        let (without, with) = (finish(n), finish(n + 1));
        let taken = &items[..n];
        let commitments = |item: &T| [item.promised(), Some(item.deadline())];
        let breaks = (taken.iter().flat_map(commitments).flatten())
            .any(|by| kept(without, by) && !kept(with, by));
        if breaks {
            return n;
        }
        let late = taken
            .iter()
            .any(|item| item.promised().is_some_and(|by| !kept(without, by)));
        // Rounding of a fitted cost can make a proportional one look a nanosecond cheaper
        // in one batch than in two.
        let saves = (cost(n) + cost(1)).saturating_sub(cost(n + 1)) > SAVING_NOISE;
        if late && !saves {
            return n;
        }
    }
    items.len()
}

/// A saving below this is the rounding of a fitted cost, not a fixed part.
const SAVING_NOISE: Duration = Duration::from_micros(10);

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

    /// Invariant 8 of the engine's notes (where a batch costs the sum of its items).
    #[test]
    fn a_joiner_never_breaks_a_commitment_that_can_still_be_kept() {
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
        // An item past its promise still runs, alone: with no fixed part to share, a later one
        // would only make it later.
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

    /// Invariant 6: an item stands at its place, not its deadline.
    #[test]
    fn items_leave_in_place_order() {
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

    /// Invariant 8, with a fixed part: 3 s a batch, 1 s an item (long, so the test's own
    /// time is nothing beside the margins).
    #[test]
    fn a_late_batch_takes_in_joiners_that_save_time() {
        let now = Instant::now();
        let ms = Duration::from_millis;
        let cost = |n: usize| ms(3000) + ms(1000) * n as u32;
        let q = JobQueue::new(8);
        let numbers = |b: Vec<Promised>| b.into_iter().map(|p| p.0).collect::<Vec<_>>();
        let pop = || numbers(q.pop_batch(8, Duration::ZERO, cost).unwrap());
        let far = now + Duration::from_secs(60);
        // 1 is past its promise, its deadline far: each joiner saves 3 s and keeps every
        // deadline, so all join (closing the batch at its first late item would run 1 alone).
        let mut r = q.try_reserve(3).unwrap();
        r.push(Promised(1, far, Some(now)));
        r.push(Promised(2, far + ms(1), Some(far)));
        r.push(Promised(3, far + ms(2), None));
        assert_eq!(pop(), [1, 2, 3]);
        // 4 is late for its promise but can still make its deadline alone (4 s ≤ 4.5 s), not
        // with a joiner (5 s): the joiner waits.
        r = q.try_reserve(2).unwrap();
        r.push(Promised(4, now + ms(4500), Some(now)));
        r.push(Promised(5, far, None));
        assert_eq!(pop(), [4]);
        assert_eq!(pop(), [5]);
        // A joiner still keeps the promise of an item that is not late: 6, promised in 5.5 s,
        // with 9 (late) ahead of it, takes no joiner (6 s), though 9 alone would have.
        r = q.try_reserve(4).unwrap();
        r.push(Promised(9, far - ms(2), Some(now)));
        r.push(Promised(6, far - ms(1), Some(now + ms(5500))));
        r.push(Promised(7, far, None));
        r.push(Promised(8, far + ms(1), None));
        drop(r);
        assert_eq!(pop(), [9, 6]);
        assert_eq!(pop(), [7, 8]);
    }

    /// An item that can be killed from outside, as a job whose client leaves.
    #[derive(Debug)]
    struct Mortal(u32, Arc<std::sync::atomic::AtomicBool>);

    impl Queued for Mortal {
        fn deadline(&self) -> Instant {
            Instant::now() + Duration::from_secs(600)
        }
        fn enqueued(&self) -> Instant {
            Instant::now() - Duration::from_secs(60)
        }
        fn is_dead(&self, _now: Instant) -> bool {
            self.1.load(std::sync::atomic::Ordering::SeqCst)
        }
    }

    /// Invariant 5.
    #[test]
    fn a_dead_item_holds_no_place() {
        use std::sync::atomic::{AtomicBool, Ordering};
        let buried = Arc::new(Mutex::new(Vec::new()));
        let undertaker: Undertaker<Mortal> = {
            let buried = Arc::clone(&buried);
            Box::new(move |m: Mortal| buried.lock().unwrap().push(m.0))
        };
        let q = JobQueue::with_hooks(2, None, Some(undertaker));
        let lives: Vec<_> = (0..2).map(|_| Arc::new(AtomicBool::new(false))).collect();
        let mut r = q.try_reserve(2).unwrap();
        r.push(Mortal(1, Arc::clone(&lives[0])));
        r.push(Mortal(2, Arc::clone(&lives[1])));
        assert_eq!(q.try_reserve(1).err(), Some(Refused::Full));
        lives[0].store(true, Ordering::SeqCst);
        // Gone from the count and the backlog at the first look, its place free, answered.
        assert_eq!((q.occupancy(), q.depth()), (1, 1));
        assert_eq!(*buried.lock().unwrap(), [1]);
        let mut place = q.try_reserve(1).unwrap();
        // A worker never gets one that dies while queued.
        lives[1].store(true, Ordering::SeqCst);
        place.push(Mortal(3, Arc::new(AtomicBool::new(false))));
        drop((r, place));
        let batch = q.pop_batch(8, Duration::ZERO, FREE).unwrap();
        assert_eq!(batch.iter().map(|m| m.0).collect::<Vec<_>>(), [3]);
        assert_eq!(*buried.lock().unwrap(), [1, 2]);
    }

    /// Invariant 1: a decision under way holds the queue, so one made at the same time waits
    /// and is made on a backlog that holds the first one's reservation.
    #[test]
    fn admission_decides_and_reserves_in_one_step() {
        use std::sync::mpsc::channel;
        let q = JobQueue::<It>::new(8);
        let (inside, inside_rx) = channel();
        let (go, go_rx) = channel::<()>();
        let first = {
            let q = Arc::clone(&q);
            thread::spawn(move || {
                q.try_reserve_with(1, |seen| {
                    inside.send(seen).unwrap();
                    go_rx.recv().unwrap();
                    Ok::<_, ()>(None)
                })
            })
        };
        assert_eq!(inside_rx.recv().unwrap(), 0);
        let (started, started_rx) = channel();
        let second = {
            let q = Arc::clone(&q);
            thread::spawn(move || {
                started.send(()).unwrap();
                let mut seen = None;
                let r = q.try_reserve_with(1, |occupancy| {
                    seen = Some(occupancy);
                    Ok::<_, ()>(None)
                });
                (seen, r)
            })
        };
        started_rx.recv().unwrap();
        // Time for the second to overtake, were it able to (the verdict does not depend on
        // it: with one step the second always waits).
        thread::sleep(Duration::from_millis(50));
        go.send(()).unwrap();
        let _first = first.join().unwrap().unwrap();
        let (seen, _second) = second.join().unwrap();
        assert_eq!((seen, _second.is_ok()), (Some(1), true));
        // A refusal reserves nothing.
        let refused = q.try_reserve_with(3, |_| Err::<Option<Instant>, _>("no"));
        assert!(matches!(refused, Err(RefusedWith::Decided("no"))));
        assert_eq!(q.occupancy(), 2);
    }
}
