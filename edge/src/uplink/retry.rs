//! Retry delays: exponential backoff with jitter, computed by `backon` and never slept on.
//!
//! [`RetryPolicy::next_delay`] answers how long to wait before retry number `attempt` (0 for the
//! first retry after the first failure), or `None` once the policy gives up. It is a pure
//! function of the policy, the attempt and a key (the planner passes the item id, so items that
//! failed together do not retry in lockstep).
//!
//! The delays come from backon's [`ExponentialBuilder`] (backon 1.7): the base delay is
//! `min_delay × factor^attempt`, capped at `max_delay`; with jitter on, backon adds a random
//! share of the base, so a delay lies in `[base, 2 × base)` — with jitter, delays can reach up
//! to twice `max_delay`. backon's jitter is seedable (`with_jitter_seed`), so no randomness of
//! our own is needed: each answer builds a fresh backoff seeded from (policy seed, key,
//! attempt) and reads its `attempt`-th delay, which makes every answer reproducible. Once the
//! base has reached `max_delay` the iteration is cut short (the base no longer changes), so a
//! high attempt number costs no more than the climb to the cap.
//!
//! The seed decorrelates devices: give each device its own ([`RetryPolicy::seeded_from`] with
//! the device id) so a fleet that lost the cloud at the same moment does not come back at the
//! same moment either.

use std::time::Duration;

use backon::{BackoffBuilder, ExponentialBuilder};

/// How failures are retried.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RetryPolicy {
    /// The first delay (before jitter).
    pub min_delay: Duration,
    /// The largest base delay (jitter can add up to as much again).
    pub max_delay: Duration,
    /// Growth per attempt (at least 1).
    pub factor: f32,
    /// Retries before giving up; `None`: never give up (the uplink's default, a ship may be out
    /// of range for days).
    pub max_times: Option<u32>,
    /// Whether to add jitter.
    pub jitter: bool,
    /// Seed of the jitter.
    pub seed: u64,
}

impl Default for RetryPolicy {
    /// 1 s doubling to 5 min, with jitter, unlimited, seed 0.
    fn default() -> Self {
        RetryPolicy {
            min_delay: Duration::from_secs(1),
            max_delay: Duration::from_secs(300),
            factor: 2.0,
            max_times: None,
            jitter: true,
            seed: 0,
        }
    }
}

impl RetryPolicy {
    /// The default policy with its jitter seeded from `bytes` (e.g. the device id).
    pub fn seeded_from(bytes: &[u8]) -> RetryPolicy {
        let hash = blake3::hash(bytes);
        let mut seed = [0u8; 8];
        seed.copy_from_slice(&hash.as_bytes()[..8]);
        RetryPolicy {
            seed: u64::from_le_bytes(seed),
            ..RetryPolicy::default()
        }
    }

    /// The same policy with another seed.
    pub fn with_seed(self, seed: u64) -> RetryPolicy {
        RetryPolicy { seed, ..self }
    }

    /// The delay before retry `attempt` (0-based), or `None` when the policy gives up. Same as
    /// [`next_delay_for`](Self::next_delay_for) with key 0.
    pub fn next_delay(&self, attempt: u32) -> Option<Duration> {
        self.next_delay_for(0, attempt)
    }

    /// The delay before retry `attempt` (0-based) of the thing named `key`, or `None` when the
    /// policy gives up. Without jitter, `key` makes no difference.
    pub fn next_delay_for(&self, key: u64, attempt: u32) -> Option<Duration> {
        if self.max_times.is_some_and(|max| attempt >= max) {
            return None;
        }
        let steps = attempt.min(self.steps_to_cap());
        let seed = splitmix64(self.seed ^ splitmix64(key ^ splitmix64(u64::from(attempt))));
        let mut builder = ExponentialBuilder::new()
            .with_min_delay(self.min_delay)
            .with_max_delay(self.max_delay.max(self.min_delay))
            .with_factor(self.factor_used())
            .without_max_times()
            .with_jitter_seed(seed);
        if self.jitter {
            builder = builder.with_jitter();
        }
        builder.build().nth(steps as usize)
    }

    /// The base delay (before jitter) of retry `attempt`: `min(min_delay × factor^attempt,
    /// max_delay)`. For reading and testing; [`next_delay`](Self::next_delay) is the answer.
    pub fn base_delay(&self, attempt: u32) -> Duration {
        let max = self.max_delay.max(self.min_delay);
        let grown =
            self.min_delay.as_secs_f64() * f64::from(self.factor_used()).powf(f64::from(attempt));
        if grown >= max.as_secs_f64() {
            max
        } else {
            Duration::from_secs_f64(grown)
        }
    }

    fn factor_used(&self) -> f32 {
        if self.factor >= 1.0 {
            self.factor
        } else {
            1.0
        }
    }

    /// Attempts after which the base delay no longer grows (with a margin of two for
    /// backon's rounding).
    fn steps_to_cap(&self) -> u32 {
        let factor = f64::from(self.factor_used());
        let min = self.min_delay.as_secs_f64();
        let max = self.max_delay.as_secs_f64();
        if factor <= 1.0 || min <= 0.0 || max <= min {
            return 2;
        }
        let steps = ((max / min).ln() / factor.ln()).ceil();
        if steps.is_finite() && steps < 10_000.0 {
            steps as u32 + 2
        } else {
            10_000
        }
    }
}

/// SplitMix64's finaliser: spreads nearby inputs (attempt 1, 2, 3) over the whole seed space.
fn splitmix64(x: u64) -> u64 {
    let mut z = x.wrapping_add(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn policy() -> RetryPolicy {
        RetryPolicy {
            min_delay: Duration::from_millis(500),
            max_delay: Duration::from_secs(60),
            factor: 2.0,
            max_times: None,
            jitter: true,
            seed: 42,
        }
    }

    #[test]
    fn without_jitter_delays_double_up_to_the_cap() {
        let p = RetryPolicy {
            jitter: false,
            ..policy()
        };
        let delays: Vec<u64> = (0..10)
            .map(|a| p.next_delay(a).unwrap().as_millis() as u64)
            .collect();
        assert_eq!(
            delays,
            [500, 1_000, 2_000, 4_000, 8_000, 16_000, 32_000, 60_000, 60_000, 60_000]
        );
        for a in 0..10 {
            assert_eq!(p.next_delay(a), Some(p.base_delay(a)));
        }
    }

    #[test]
    fn jittered_delays_grow_within_bounds() {
        let p = policy();
        for key in 0..50u64 {
            let mut previous_base = Duration::ZERO;
            for attempt in 0..20 {
                let base = p.base_delay(attempt);
                let d = p.next_delay_for(key, attempt).unwrap();
                assert!(
                    d >= base && d < base * 2,
                    "key {key} attempt {attempt}: {d:?} vs {base:?}"
                );
                assert!(base >= previous_base, "bases never shrink");
                previous_base = base;
            }
        }
        // Over many keys, the jitter really spreads: not all the same, and both halves used.
        let firsts: Vec<Duration> = (0..200).map(|k| p.next_delay_for(k, 3).unwrap()).collect();
        let base = p.base_delay(3);
        let low = firsts.iter().filter(|d| **d < base + base / 2).count();
        assert!((40..160).contains(&low), "{low} of 200 in the lower half");
    }

    #[test]
    fn answers_are_reproducible_and_depend_on_seed_and_key() {
        let p = policy();
        for a in 0..30 {
            assert_eq!(p.next_delay_for(7, a), p.next_delay_for(7, a));
        }
        let seq =
            |p: &RetryPolicy, key| (0..8).map(|a| p.next_delay_for(key, a)).collect::<Vec<_>>();
        assert_ne!(seq(&p, 1), seq(&p, 2), "keys decorrelate items");
        assert_ne!(
            seq(&p, 1),
            seq(&p.with_seed(43), 1),
            "seeds decorrelate devices"
        );
        assert_ne!(
            RetryPolicy::seeded_from(b"device-a").seed,
            RetryPolicy::seeded_from(b"device-b").seed
        );
        assert_eq!(
            RetryPolicy::seeded_from(b"device-a"),
            RetryPolicy::seeded_from(b"device-a")
        );
    }

    #[test]
    fn gives_up_after_max_times() {
        let p = RetryPolicy {
            max_times: Some(3),
            ..policy()
        };
        assert!(p.next_delay(0).is_some());
        assert!(p.next_delay(2).is_some());
        assert_eq!(p.next_delay(3), None);
        assert_eq!(p.next_delay(u32::MAX), None);
        assert_eq!(
            RetryPolicy {
                max_times: Some(0),
                ..policy()
            }
            .next_delay(0),
            None
        );
    }

    #[test]
    fn unlimited_means_unlimited_and_cheap() {
        let p = RetryPolicy::default();
        let d = p.next_delay(u32::MAX).unwrap();
        assert!(d >= p.max_delay && d < p.max_delay * 2);
        assert!(
            p.steps_to_cap() < 20,
            "1 s doubling reaches 5 min in 9 steps"
        );
    }

    #[test]
    fn odd_settings_do_not_misbehave() {
        // A factor below 1 is treated as 1: constant delays.
        let flat = RetryPolicy {
            factor: 0.5,
            jitter: false,
            ..policy()
        };
        assert_eq!(flat.next_delay(9), Some(Duration::from_millis(500)));
        // A max below the min: the min is the cap.
        let inverted = RetryPolicy {
            max_delay: Duration::from_millis(1),
            jitter: false,
            ..policy()
        };
        assert_eq!(inverted.next_delay(5), Some(Duration::from_millis(500)));
        // Zero delays stay zero.
        let zero = RetryPolicy {
            min_delay: Duration::ZERO,
            ..policy()
        };
        assert_eq!(zero.next_delay(4), Some(Duration::ZERO));
    }
}
