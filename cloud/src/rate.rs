//! Abuse limits (`[rate]`, docs/api.md § Rate limits): token buckets per client address and
//! per device, so that a flooding device or a stranger cannot starve the others or fill the
//! service's memory with work; a request over its bucket is answered `429 rate_limited` with
//! `Retry-After`, before any work is done. Counted in `/metrics` as
//! `eds_rate_limited_total{scope="source"|"device"}`.
//!
//! The defaults are high enough for a fleet's uplinks on one address (a whole dock behind one
//! NAT) and low enough to bound a flood; both are set in the configuration.

use std::collections::HashMap;
use std::sync::Mutex;
use std::time::{Duration, Instant};

use serde::Deserialize;

/// `[rate]` of the configuration.
#[derive(Debug, Clone, Copy, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RateConfig {
    /// Requests per second per client address (0: no limit).
    #[serde(default = "default_source_rate")]
    pub per_source_per_s: f64,
    /// Burst per client address.
    #[serde(default = "default_source_burst")]
    pub per_source_burst: f64,
    /// Requests per second per device (`/v1/devices/{device}/…`; 0: no limit).
    #[serde(default = "default_device_rate")]
    pub per_device_per_s: f64,
    /// Burst per device.
    #[serde(default = "default_device_burst")]
    pub per_device_burst: f64,
    /// Longest a request may take, body included, before `408 request_timeout`.
    #[serde(default = "default_timeout")]
    pub request_timeout_secs: u64,
}

fn default_source_rate() -> f64 {
    2000.0
}
fn default_source_burst() -> f64 {
    4000.0
}
fn default_device_rate() -> f64 {
    1000.0
}
fn default_device_burst() -> f64 {
    2000.0
}
fn default_timeout() -> u64 {
    300
}

impl Default for RateConfig {
    fn default() -> Self {
        RateConfig {
            per_source_per_s: default_source_rate(),
            per_source_burst: default_source_burst(),
            per_device_per_s: default_device_rate(),
            per_device_burst: default_device_burst(),
            request_timeout_secs: default_timeout(),
        }
    }
}

impl RateConfig {
    /// Checks the values; the error names the key.
    pub fn check(&self) -> Result<(), String> {
        for (k, v) in [
            ("per_source_per_s", self.per_source_per_s),
            ("per_source_burst", self.per_source_burst),
            ("per_device_per_s", self.per_device_per_s),
            ("per_device_burst", self.per_device_burst),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(format!("[rate] {k} = {v}: expected a number >= 0"));
            }
        }
        if self.per_source_per_s > 0.0 && self.per_source_burst < 1.0 {
            return Err("[rate] per_source_burst must be >= 1 when per_source_per_s > 0".into());
        }
        if self.per_device_per_s > 0.0 && self.per_device_burst < 1.0 {
            return Err("[rate] per_device_burst must be >= 1 when per_device_per_s > 0".into());
        }
        if self.request_timeout_secs == 0 {
            return Err("[rate] request_timeout_secs must be >= 1".into());
        }
        Ok(())
    }
}

/// Most buckets kept before full ones are forgotten (a bucket at its burst is the same as no
/// bucket).
const MAX_BUCKETS: usize = 100_000;

/// Token buckets by key.
#[derive(Debug)]
pub struct Buckets {
    rate: f64,
    burst: f64,
    map: Mutex<HashMap<String, (f64, Instant)>>,
}

impl Buckets {
    /// `rate` tokens a second up to `burst`; `None` when `rate` is 0 (no limit).
    pub fn new(rate: f64, burst: f64) -> Option<Buckets> {
        (rate > 0.0).then(|| Buckets {
            rate,
            burst: burst.max(1.0),
            map: Mutex::new(HashMap::new()),
        })
    }

    /// Takes a token for `key`, or says how long until one is there.
    pub fn take(&self, key: &str, now: Instant) -> Result<(), Duration> {
        self.refill(key, now, true)
    }

    /// Whether `key` has a token, without taking it (see [`Buckets::charge`]).
    pub fn check(&self, key: &str, now: Instant) -> Result<(), Duration> {
        self.refill(key, now, false)
    }

    /// Takes a token for `key` after the fact: a request that [`Buckets::check`] let through
    /// and that turned out to be the key's own (accepted). Requests in flight together may
    /// leave the bucket in debt, at most one burst deep.
    pub fn charge(&self, key: &str) {
        let mut m = self.map.lock().unwrap_or_else(|e| e.into_inner());
        if let Some((tokens, _)) = m.get_mut(key) {
            *tokens = (*tokens - 1.0).max(-self.burst);
        }
    }

    fn refill(&self, key: &str, now: Instant, take: bool) -> Result<(), Duration> {
        let mut m = self.map.lock().unwrap_or_else(|e| e.into_inner());
        if m.len() >= MAX_BUCKETS && !m.contains_key(key) {
            let (rate, burst) = (self.rate, self.burst);
            m.retain(|_, (t, at)| {
                *t + now.saturating_duration_since(*at).as_secs_f64() * rate < burst
            });
        }
        let (tokens, at) = m.entry(key.to_owned()).or_insert((self.burst, now));
        *tokens = (*tokens + now.saturating_duration_since(*at).as_secs_f64() * self.rate)
            .min(self.burst);
        *at = now;
        if *tokens >= 1.0 {
            if take {
                *tokens -= 1.0;
            }
            Ok(())
        } else {
            Err(Duration::from_secs_f64((1.0 - *tokens) / self.rate))
        }
    }
}

/// The service's limiters.
#[derive(Debug)]
pub struct Limiter {
    /// Per client address.
    pub source: Option<Buckets>,
    /// Per device.
    pub device: Option<Buckets>,
}

impl Limiter {
    /// From the configuration.
    pub fn new(c: &RateConfig) -> Limiter {
        Limiter {
            source: Buckets::new(c.per_source_per_s, c.per_source_burst),
            device: Buckets::new(c.per_device_per_s, c.per_device_burst),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_bucket_allows_its_burst_then_its_rate() {
        let b = Buckets::new(10.0, 3.0).unwrap();
        let t0 = Instant::now();
        for _ in 0..3 {
            assert!(b.take("a", t0).is_ok());
        }
        let wait = b.take("a", t0).unwrap_err();
        assert!(
            wait <= Duration::from_millis(100) && wait > Duration::ZERO,
            "{wait:?}"
        );
        assert!(b.take("b", t0).is_ok(), "buckets are per key");
        assert!(b.take("a", t0 + Duration::from_millis(110)).is_ok());
        assert!(Buckets::new(0.0, 5.0).is_none());
        // check() takes nothing; charge() takes after the fact.
        let c = Buckets::new(1.0, 1.0).unwrap();
        for _ in 0..5 {
            assert!(c.check("d", t0).is_ok());
        }
        c.charge("d");
        assert!(c.check("d", t0).is_err());
        let bad = RateConfig {
            per_device_per_s: f64::NAN,
            ..RateConfig::default()
        };
        assert!(bad.check().unwrap_err().contains("per_device_per_s"));
    }
}
