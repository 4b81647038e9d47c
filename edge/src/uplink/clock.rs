//! Time for the uplink policies, read only through a [`Clock`].
//!
//! The shaper, the planner and the retry policy never call `std::time` themselves: they are
//! handed a [`Now`] (or its monotonic part, [`Millis`]) that the caller read from a clock. The
//! running uplink reads a [`SystemClock`]; tests drive a [`ManualClock`] forward by hand, so a
//! day of link time runs in microseconds and every result is reproducible.
//!
//! Two readings make up a [`Now`]:
//!
//! - [`Millis`]: monotonic milliseconds since the clock's origin, for rates, waits and
//!   backoff. It never goes backwards on a [`SystemClock`]; code that subtracts two of them
//!   saturates at zero anyway, so a [`ManualClock`] set backwards cannot make it panic.
//! - [`UnixMillis`]: wall-clock milliseconds since the Unix epoch (UTC), only for the daily byte
//!   budget, which resets at 00:00 UTC.

use std::fmt;
use std::ops::Add;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

/// Milliseconds in a UTC day.
pub const DAY_MS: u64 = 86_400_000;

/// A monotonic instant: milliseconds since the origin of the [`Clock`] that produced it.
///
/// Instants of different clocks are not comparable.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct Millis(pub u64);

impl Millis {
    /// The time from `earlier` to `self`, zero when `earlier` is later.
    pub fn saturating_since(self, earlier: Millis) -> Duration {
        Duration::from_millis(self.0.saturating_sub(earlier.0))
    }
}

impl Add<Duration> for Millis {
    type Output = Millis;

    /// `self + d`, with `d` rounded up to a whole millisecond (so that waiting the sum never
    /// ends early), saturating at `u64::MAX`.
    fn add(self, d: Duration) -> Millis {
        Millis(self.0.saturating_add(ceil_ms(d)))
    }
}

impl fmt::Display for Millis {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{} ms", self.0)
    }
}

/// Wall-clock time: milliseconds since 1970-01-01T00:00:00Z.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct UnixMillis(pub u64);

impl UnixMillis {
    /// The UTC day number (days since the epoch): the key of the daily byte budget.
    pub fn utc_day(self) -> u64 {
        self.0 / DAY_MS
    }

    /// Time left until the next 00:00 UTC (never zero: at midnight exactly, a whole day).
    pub fn until_next_utc_day(self) -> Duration {
        Duration::from_millis(DAY_MS - self.0 % DAY_MS)
    }
}

/// One reading of a [`Clock`]: both its monotonic and its wall-clock time.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Now {
    /// Monotonic time, for rates, waits and backoff.
    pub mono: Millis,
    /// Wall-clock time, for the daily budget.
    pub wall: UnixMillis,
}

/// A source of time. The only way the uplink policies learn what time it is.
pub trait Clock: Send + Sync + fmt::Debug {
    /// The current time.
    fn now(&self) -> Now;
}

impl<C: Clock + ?Sized> Clock for &C {
    fn now(&self) -> Now {
        (**self).now()
    }
}

impl<C: Clock + ?Sized> Clock for std::sync::Arc<C> {
    fn now(&self) -> Now {
        (**self).now()
    }
}

/// The machine's clocks: [`Instant`] for the monotonic part (origin: when the clock was made),
/// [`SystemTime`] for the wall clock.
#[derive(Debug, Clone, Copy)]
pub struct SystemClock {
    origin: Instant,
}

impl SystemClock {
    /// A clock whose monotonic origin is now.
    pub fn new() -> Self {
        SystemClock {
            origin: Instant::now(),
        }
    }
}

impl Default for SystemClock {
    fn default() -> Self {
        Self::new()
    }
}

impl Clock for SystemClock {
    fn now(&self) -> Now {
        let mono = u64::try_from(self.origin.elapsed().as_millis()).unwrap_or(u64::MAX);
        // A wall clock before 1970 reads as the epoch; the budget then counts into day 0.
        let wall = SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .map(|d| u64::try_from(d.as_millis()).unwrap_or(u64::MAX))
            .unwrap_or(0);
        Now {
            mono: Millis(mono),
            wall: UnixMillis(wall),
        }
    }
}

/// A clock that moves only when told to: [`advance`](ManualClock::advance) moves both readings,
/// [`set`](ManualClock::set) and [`set_wall`](ManualClock::set_wall) jump. Shared between threads
/// by reference or `Arc`.
#[derive(Debug, Default)]
pub struct ManualClock {
    mono_ms: AtomicU64,
    wall_ms: AtomicU64,
}

impl ManualClock {
    /// A clock reading `now`.
    pub fn new(now: Now) -> Self {
        ManualClock {
            mono_ms: AtomicU64::new(now.mono.0),
            wall_ms: AtomicU64::new(now.wall.0),
        }
    }

    /// A clock at monotonic 0 and the given wall-clock time.
    pub fn at_wall(wall: UnixMillis) -> Self {
        Self::new(Now {
            mono: Millis(0),
            wall,
        })
    }

    /// Moves both readings forward by `d` (rounded up to a whole millisecond).
    pub fn advance(&self, d: Duration) {
        let ms = ceil_ms(d);
        saturating_fetch_add(&self.mono_ms, ms);
        saturating_fetch_add(&self.wall_ms, ms);
    }

    /// Sets both readings.
    pub fn set(&self, now: Now) {
        self.mono_ms.store(now.mono.0, Ordering::SeqCst);
        self.wall_ms.store(now.wall.0, Ordering::SeqCst);
    }

    /// Sets the wall clock only (a clock correction, a jump across midnight); the monotonic
    /// reading is left alone.
    pub fn set_wall(&self, wall: UnixMillis) {
        self.wall_ms.store(wall.0, Ordering::SeqCst);
    }
}

impl Clock for ManualClock {
    fn now(&self) -> Now {
        Now {
            mono: Millis(self.mono_ms.load(Ordering::SeqCst)),
            wall: UnixMillis(self.wall_ms.load(Ordering::SeqCst)),
        }
    }
}

fn saturating_fetch_add(cell: &AtomicU64, ms: u64) {
    // Infallible: the closure always returns Some.
    let _ = cell.fetch_update(Ordering::SeqCst, Ordering::SeqCst, |v| {
        Some(v.saturating_add(ms))
    });
}

/// `d` in whole milliseconds, rounded up, saturating.
pub(crate) fn ceil_ms(d: Duration) -> u64 {
    let ms = d.as_nanos().div_ceil(1_000_000);
    u64::try_from(ms).unwrap_or(u64::MAX)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn manual_clock_moves_only_when_told() {
        let clock = ManualClock::at_wall(UnixMillis(1_000));
        assert_eq!(clock.now().mono, Millis(0));
        clock.advance(Duration::from_millis(250));
        assert_eq!(
            clock.now(),
            Now {
                mono: Millis(250),
                wall: UnixMillis(1_250)
            }
        );
        clock.set_wall(UnixMillis(5));
        assert_eq!(clock.now().mono, Millis(250));
        assert_eq!(clock.now().wall, UnixMillis(5));
        clock.set(Now::default());
        assert_eq!(clock.now(), Now::default());
    }

    #[test]
    fn advance_rounds_up_to_whole_milliseconds() {
        let clock = ManualClock::default();
        clock.advance(Duration::from_micros(1));
        assert_eq!(clock.now().mono, Millis(1));
        assert_eq!(Millis(10) + Duration::from_micros(1_001), Millis(12));
        assert_eq!(Millis(u64::MAX) + Duration::from_secs(1), Millis(u64::MAX));
    }

    #[test]
    fn differences_saturate_at_zero() {
        assert_eq!(
            Millis(5).saturating_since(Millis(9)),
            Duration::ZERO,
            "a clock set backwards reads as no time passed"
        );
        assert_eq!(
            Millis(9).saturating_since(Millis(5)),
            Duration::from_millis(4)
        );
    }

    #[test]
    fn utc_days_and_time_to_midnight() {
        let just_before = UnixMillis(3 * DAY_MS - 1);
        assert_eq!(just_before.utc_day(), 2);
        assert_eq!(just_before.until_next_utc_day(), Duration::from_millis(1));
        let midnight = UnixMillis(3 * DAY_MS);
        assert_eq!(midnight.utc_day(), 3);
        assert_eq!(midnight.until_next_utc_day(), Duration::from_millis(DAY_MS));
    }

    #[test]
    fn system_clock_is_monotonic_and_near_the_wall() {
        let clock = SystemClock::new();
        let a = clock.now();
        let b = clock.now();
        assert!(b.mono >= a.mono);
        // 2020-01-01 or later: the machine's clock is set.
        assert!(a.wall.0 > 1_577_836_800_000);
        let shared: std::sync::Arc<dyn Clock> = std::sync::Arc::new(clock);
        assert!(shared.now().mono >= b.mono);
    }
}
