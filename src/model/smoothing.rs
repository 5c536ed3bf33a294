//! A vehicle's smoothed alert: the mean probability of its frames within a time window, and an
//! alert state with hysteresis, so one noisy frame neither raises nor drops an alert. The
//! service keeps one per vehicle stream; the eval runner replays each clip through one.

use std::collections::VecDeque;

/// Smoothing settings, resolved (pack values over the server's defaults).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Smoothing {
    /// Frames whose timestamp is within this many seconds of the vehicle's newest answered
    /// frame are averaged.
    pub window_s: f64,
    /// The alert turns on when the smoothed probability reaches this…
    pub on: f32,
    /// …and off only when it falls below this (≤ `on`).
    pub off: f32,
}

/// The window when neither the pack nor the server sets one, s.
pub const DEFAULT_WINDOW_S: f64 = 1.5;
/// How far below the on threshold the alert turns off when neither says.
pub const DEFAULT_OFF_MARGIN: f32 = 0.1;

impl Smoothing {
    /// The pack's settings, the rest from `window_s` and `off_margin` below the on threshold
    /// (which defaults to the pack's alert threshold).
    pub fn resolve(
        pack: super::AlertSmoothing,
        alert_threshold: f32,
        window_s: f64,
        off_margin: f32,
    ) -> Self {
        let on = pack.on.unwrap_or(alert_threshold);
        Smoothing {
            window_s: pack.window_s.map_or(window_s, f64::from),
            on,
            off: pack.off.unwrap_or((on - off_margin).max(0.0)),
        }
    }
}

/// Most frames kept per vehicle: a vehicle sending faster than this many frames per window is
/// averaged over its newest ones, so its memory stays bounded.
pub const MAX_FRAMES: usize = 16;

/// One vehicle's recent answers and its alert state.
#[derive(Debug, Clone, Default)]
pub struct Smoother {
    /// `(timestamp, probability)`, oldest first, timestamps distinct.
    frames: VecDeque<(f64, f32)>,
    alert: bool,
}

/// What the answer for one frame reports about its vehicle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Smoothed {
    /// Mean probability of the frames in the window ending at the newest frame.
    pub probability: f32,
    /// The alert state after this frame.
    pub alert: bool,
    /// Frames averaged.
    pub frames: usize,
}

impl Smoother {
    /// Adds the answer for the frame at `timestamp`. A frame arriving out of order is placed by
    /// its timestamp (one older than the window counts for nothing); a second answer for the
    /// same timestamp replaces the first instead of counting twice. The state changes only by
    /// the thresholds: on at `on`, off below `off`.
    pub fn add(&mut self, settings: &Smoothing, timestamp: f64, probability: f32) -> Smoothed {
        let at = self.frames.partition_point(|&(t, _)| t < timestamp);
        let full = self.frames.len() >= MAX_FRAMES;
        match self.frames.get_mut(at) {
            Some(frame) if frame.0 == timestamp => frame.1 = probability,
            // Full: the oldest makes room (so the buffer never grows past the bound), unless
            // this frame is older still and counts for nothing.
            _ if full => {
                if at > 0 {
                    self.frames.pop_front();
                    self.frames.insert(at - 1, (timestamp, probability));
                }
            }
            _ => self.frames.insert(at, (timestamp, probability)),
        }
        let newest = self.frames.back().map_or(timestamp, |f| f.0);
        while self
            .frames
            .front()
            .is_some_and(|&(t, _)| t < newest - settings.window_s)
        {
            self.frames.pop_front();
        }
        let n = self.frames.len().max(1);
        let mean = self.frames.iter().map(|f| f.1 as f64).sum::<f64>() / n as f64;
        let mean = mean as f32;
        if !self.alert && mean >= settings.on {
            self.alert = true;
        } else if self.alert && mean < settings.off {
            self.alert = false;
        }
        Smoothed {
            probability: mean,
            alert: self.alert,
            frames: self.frames.len(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const S: Smoothing = Smoothing {
        window_s: 1.5,
        on: 0.6,
        off: 0.4,
    };

    fn run(frames: &[(f64, f32)]) -> Vec<Smoothed> {
        let mut s = Smoother::default();
        frames.iter().map(|&(t, p)| s.add(&S, t, p)).collect()
    }

    #[test]
    fn one_noisy_frame_neither_raises_nor_drops_the_alert() {
        // Quiet, one spike: the mean of the window stays below `on`.
        let quiet = run(&[(0.0, 0.1), (0.5, 0.1), (1.0, 0.95), (1.5, 0.1)]);
        assert!(quiet.iter().all(|s| !s.alert), "{quiet:?}");
        // Sustained high: on; one low frame keeps the mean above `off`: still on.
        let high = run(&[(0.0, 0.9), (0.5, 0.9), (1.0, 0.9), (1.5, 0.05), (2.0, 0.9)]);
        assert_eq!(
            high.iter().map(|s| s.alert).collect::<Vec<_>>(),
            [true, true, true, true, true]
        );
        // Sustained low afterwards: off once the mean falls below `off`, not before.
        let falling = run(&[(0.0, 0.9), (0.5, 0.9), (1.0, 0.3), (1.5, 0.3), (2.0, 0.3)]);
        let states: Vec<bool> = falling.iter().map(|s| s.alert).collect();
        // Means: 0.9, 0.9, 0.7, 0.6 (0.9 0.9 0.3 0.3), 0.45 (0.9 0.3 0.3 0.3), …
        assert_eq!(states, [true, true, true, true, true]);
        let later = {
            let mut s = Smoother::default();
            for &(t, p) in &[(0.0, 0.9), (0.5, 0.9), (1.0, 0.3), (1.5, 0.3), (2.0, 0.3)] {
                s.add(&S, t, p);
            }
            s.add(&S, 2.5, 0.3)
        };
        assert!(!later.alert, "{later:?}");
    }

    #[test]
    fn the_window_is_by_timestamp_and_hysteresis_holds_between_thresholds() {
        // Mean 0.5 is between off and on: the state stays what it was.
        let from_off = run(&[(0.0, 0.5), (0.5, 0.5)]);
        assert!(from_off.iter().all(|s| !s.alert));
        let from_on = run(&[(0.0, 0.7), (10.0, 0.5)]);
        assert!(from_on[0].alert && from_on[1].alert, "{from_on:?}");
        // 10 s later, the old frame is out of the window.
        assert_eq!(from_on[1].frames, 1);
        assert_eq!(from_on[1].probability, 0.5);
    }

    #[test]
    fn out_of_order_and_duplicate_timestamps_count_once() {
        let mut s = Smoother::default();
        s.add(&S, 1.0, 0.2);
        // Late arrival of an earlier frame: placed before, averaged with it.
        let late = s.add(&S, 0.5, 0.4);
        assert_eq!(late.frames, 2);
        assert!((late.probability - 0.3).abs() < 1e-6);
        // The same timestamp again replaces, not adds.
        let dup = s.add(&S, 1.0, 0.6);
        assert_eq!(dup.frames, 2);
        assert!((dup.probability - 0.5).abs() < 1e-6);
        // A frame older than the window counts for nothing.
        let ancient = s.add(&S, -5.0, 1.0);
        assert_eq!(ancient.frames, 2);
        assert!((ancient.probability - 0.5).abs() < 1e-6);
    }

    #[test]
    fn memory_per_vehicle_is_bounded() {
        let mut s = Smoother::default();
        for i in 0..1000 {
            // 1000 frames within one window.
            s.add(&S, i as f64 * 1e-3, 0.5);
        }
        assert_eq!(s.frames.len(), MAX_FRAMES);
        assert!(s.frames.capacity() <= MAX_FRAMES, "{}", s.frames.capacity());
        // The newest are kept.
        assert_eq!(s.frames.back().unwrap().0, 0.999);
    }
}
