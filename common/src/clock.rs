//! One clock for the whole system: `CLOCK_MONOTONIC` nanoseconds.
//!
//! Logic never reads the clock: it takes `now` as an argument. Binaries read a [`MonotonicClock`]; lockstep
//! simulations and tests drive a [`ManualClock`].

use core::sync::atomic::{AtomicU64, Ordering};

pub const NS_PER_S: u64 = 1_000_000_000;

/// Seconds (f64) to nanoseconds, saturating at 0 for negative input.
pub fn s_to_ns(s: f64) -> u64 {
    if s <= 0.0 || !s.is_finite() {
        0
    } else {
        (s * NS_PER_S as f64).round() as u64
    }
}

/// Nanoseconds to seconds.
pub fn ns_to_s(ns: u64) -> f64 {
    ns as f64 / NS_PER_S as f64
}

/// A source of time.
pub trait Clock {
    /// Now, in `CLOCK_MONOTONIC` nanoseconds (or simulated nanoseconds).
    fn now_ns(&self) -> u64;
    /// Blocks until `deadline_ns` (absolute). A manual clock jumps to it instead.
    fn sleep_until(&self, deadline_ns: u64);
}

/// The system's monotonic clock, shared by every process on the machine.
#[derive(Debug, Clone, Copy, Default)]
pub struct MonotonicClock;

impl MonotonicClock {
    pub fn now() -> u64 {
        let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
        // SAFETY: clock_gettime writes into the timespec we own; CLOCK_MONOTONIC always exists on Linux.
        unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
        ts.tv_sec as u64 * NS_PER_S + ts.tv_nsec as u64
    }
}

impl Clock for MonotonicClock {
    fn now_ns(&self) -> u64 {
        Self::now()
    }

    /// Absolute-deadline sleep (`clock_nanosleep(TIMER_ABSTIME)`): no drift accumulates across periods.
    fn sleep_until(&self, deadline_ns: u64) {
        let ts = libc::timespec {
            tv_sec: (deadline_ns / NS_PER_S) as libc::time_t,
            tv_nsec: (deadline_ns % NS_PER_S) as libc::c_long,
        };
        // SAFETY: plain syscall with a timespec we own. An EINTR (a signal) returns early on purpose: the
        // caller's loop checks its shutdown flag and sleeps again to the same absolute deadline otherwise.
        unsafe { libc::clock_nanosleep(libc::CLOCK_MONOTONIC, libc::TIMER_ABSTIME, &ts, core::ptr::null_mut()) };
    }
}

/// A clock that moves only when told: simulated time.
#[derive(Debug, Default)]
pub struct ManualClock {
    now: AtomicU64,
}

impl ManualClock {
    pub fn new(start_ns: u64) -> Self {
        Self { now: AtomicU64::new(start_ns) }
    }
    pub fn set(&self, t_ns: u64) {
        self.now.store(t_ns, Ordering::SeqCst);
    }
    pub fn advance(&self, dt_ns: u64) {
        self.now.fetch_add(dt_ns, Ordering::SeqCst);
    }
}

impl Clock for ManualClock {
    fn now_ns(&self) -> u64 {
        self.now.load(Ordering::SeqCst)
    }
    fn sleep_until(&self, deadline_ns: u64) {
        self.now.fetch_max(deadline_ns, Ordering::SeqCst);
    }
}

/// Absolute deadlines of a fixed-rate loop: `start + k * period`. A late period is not made up by running
/// several at once: when more than one whole period was missed, the schedule skips ahead (counted).
#[derive(Debug, Clone)]
pub struct Deadlines {
    start_ns: u64,
    period_ns: u64,
    k: u64,
    skipped: u64,
}

impl Deadlines {
    pub fn new(start_ns: u64, period_ns: u64) -> Self {
        assert!(period_ns > 0, "period must be positive");
        Self { start_ns, period_ns, k: 0, skipped: 0 }
    }

    /// The deadline of the current period.
    pub fn current(&self) -> u64 {
        self.start_ns + self.k * self.period_ns
    }

    /// Moves to the next period's deadline, skipping periods that are already over at `now_ns`.
    pub fn advance(&mut self, now_ns: u64) -> u64 {
        self.k += 1;
        let next = self.current();
        if now_ns >= next + self.period_ns {
            let behind = (now_ns - next) / self.period_ns;
            self.k += behind;
            self.skipped += behind;
        }
        self.current()
    }

    pub fn period_ns(&self) -> u64 {
        self.period_ns
    }

    /// Periods skipped because the loop fell more than a period behind.
    pub fn skipped(&self) -> u64 {
        self.skipped
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn monotonic_moves_forward() {
        let a = MonotonicClock::now();
        let b = MonotonicClock::now();
        assert!(b >= a);
        assert!(a > 0);
    }

    #[test]
    fn manual_clock_sleeps_by_jumping() {
        let c = ManualClock::new(5);
        c.sleep_until(100);
        assert_eq!(c.now_ns(), 100);
        c.sleep_until(50); // never goes back
        assert_eq!(c.now_ns(), 100);
        c.advance(10);
        assert_eq!(c.now_ns(), 110);
    }

    #[test]
    fn deadlines_do_not_drift_and_skip_when_far_behind() {
        let mut d = Deadlines::new(1_000, 50);
        assert_eq!(d.current(), 1_000);
        assert_eq!(d.advance(1_010), 1_050);
        assert_eq!(d.advance(1_060), 1_100); // a late wake-up does not shift the schedule
        assert_eq!(d.advance(1_120), 1_150);
        // woke up at 1_390: the periods starting 1_200, 1_250, 1_300 are wholly over; 1_350 is running
        assert_eq!(d.advance(1_390), 1_350);
        assert_eq!(d.skipped(), 3);
    }

    #[test]
    fn seconds_conversions() {
        assert_eq!(s_to_ns(0.05), 50_000_000);
        assert_eq!(s_to_ns(-1.0), 0);
        assert_eq!(s_to_ns(f64::NAN), 0);
        assert!((ns_to_s(1_500_000_000) - 1.5).abs() < 1e-12);
    }
}
