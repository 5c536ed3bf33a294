//! Whether a batch is still wanted, asked inside the long stages.
//!
//! The vision tower and the prompt forward compute all rows of a batch together, so they can
//! only stop when *no* row is wanted any more; decoding drops single rows (`generate`). They
//! ask once per layer: a layer is the smallest unit that runs without us, so a batch nobody
//! waits for releases its worker within about one layer's time (seconds for a 3B model on a
//! small CPU, where a whole prefill takes about a minute), and the check, a handful of calls,
//! costs nothing next to a layer.

/// Asks `wanted(row)` for the rows of a batch; stops at the first wanted one.
#[derive(Clone, Copy)]
pub struct StillWanted<'a> {
    rows: usize,
    wanted: &'a dyn Fn(usize) -> bool,
}

impl<'a> StillWanted<'a> {
    pub fn new(rows: usize, wanted: &'a dyn Fn(usize) -> bool) -> Self {
        Self { rows, wanted }
    }

    /// Never stops: the entry points that cannot be cancelled.
    pub fn always() -> StillWanted<'static> {
        StillWanted {
            rows: 1,
            wanted: &|_| true,
        }
    }

    /// True while at least one row of the batch is still wanted.
    pub fn any(&self) -> bool {
        (0..self.rows).any(|row| (self.wanted)(row))
    }
}
