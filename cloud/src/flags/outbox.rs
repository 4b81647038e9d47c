//! The durable flag outbox.
//!
//! The ingest path writes `outbox/{record_hash}` (state, the [`FlagEvent`] JSON) before it
//! acknowledges the flag record, then the publisher takes over: for every entry and every sink
//! that has no `delivered/{sink}/{record_hash}` marker yet, it publishes and, once the sink has
//! acknowledged, writes the marker; an entry whose every sink has a marker is deleted. A sink
//! that is down leaves the entry in place and it is retried on the next pass (at least every
//! `interval`). Markers are kept after the entry is gone, so a flag enqueued again (an
//! idempotent re-send of the record, or the stored record of a flag that a flag frame
//! announced first: both use the record hash) is not published again to a sink that has it.
//! While an entry is still pending, enqueuing the same record hash keeps the first event.
//!
//! Several ingest replicas may run their publishers over the same store. A replica publishes an
//! entry only while it holds the entry's lease: `leases/{record_hash}/{generation:020}`, a
//! state object `{"owner", "expires_ms"}` written create-if-absent, so of two replicas trying
//! the same generation exactly one wins. The holder reads the entry and the markers, publishes,
//! writes the markers and deletes its lease (whether or not every sink took the event); a lease
//! left by a killed replica is taken over once expired, by creating the next generation (again
//! create-if-absent, so one taker wins) and deleting the older ones. Hence one replica
//! publishes each entry, and a copy is sent twice only after a crash between a sink's ack and
//! its marker, or when a holder outlives its lease (a pass stuck for longer than the lease
//! period, [`DEFAULT_LEASE`]; replicas' clocks are assumed to agree to well within it). Every
//! copy carries `record_hash`: consumers deduplicate by it, and SQS FIFO does.

use std::collections::HashSet;
use std::fmt::Write as _;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use bytes::Bytes;
use tokio::sync::Notify;
use tokio::task::JoinHandle;

use super::{FlagEvent, FlagSink};
use crate::layout;
use crate::store::{ObjectClass, ObjectStore, PutOutcome, StoreError};

/// Keys listed per store call while scanning the outbox.
const PAGE: usize = 500;
/// Shortest pause between passes of [`Outbox::spawn`], whatever interval it is given.
const MIN_INTERVAL: Duration = Duration::from_millis(10);
/// How long a publishing lease is valid (see the module notes).
pub const DEFAULT_LEASE: Duration = Duration::from_secs(30);

/// The body of a lease object.
#[derive(serde::Serialize, serde::Deserialize)]
struct Lease {
    owner: String,
    expires_ms: u64,
}

fn now_ms() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as u64)
}

/// Counters of one sink.
#[derive(Debug)]
pub struct SinkCounters {
    /// Sink name.
    pub name: &'static str,
    /// Events the sink acknowledged.
    pub published: AtomicU64,
    /// Publish attempts that failed.
    pub failed: AtomicU64,
}

/// Outbox counters, for the metrics endpoint.
#[derive(Debug)]
pub struct OutboxMetrics {
    sinks: Vec<SinkCounters>,
    /// Entries waiting for at least one sink (as of the last pass, plus enqueued since).
    pub pending: AtomicU64,
    /// Passes run.
    pub passes: AtomicU64,
    /// Store failures (listing, reading, marker writes, deletes) and unreadable entries.
    pub store_errors: AtomicU64,
}

impl OutboxMetrics {
    fn new(names: &[&'static str]) -> Self {
        OutboxMetrics {
            sinks: names
                .iter()
                .map(|&name| SinkCounters {
                    name,
                    published: AtomicU64::new(0),
                    failed: AtomicU64::new(0),
                })
                .collect(),
            pending: AtomicU64::new(0),
            passes: AtomicU64::new(0),
            store_errors: AtomicU64::new(0),
        }
    }

    /// Counters of every sink, in sink order.
    pub fn sinks(&self) -> &[SinkCounters] {
        &self.sinks
    }

    /// Counters of the sink called `name`.
    pub fn sink(&self, name: &str) -> Option<&SinkCounters> {
        self.sinks.iter().find(|s| s.name == name)
    }

    /// Events `sink` acknowledged (0 for an unknown sink).
    pub fn published(&self, sink: &str) -> u64 {
        self.sink(sink)
            .map_or(0, |s| s.published.load(Ordering::Relaxed))
    }

    /// Failed publish attempts to `sink` (0 for an unknown sink).
    pub fn failed(&self, sink: &str) -> u64 {
        self.sink(sink)
            .map_or(0, |s| s.failed.load(Ordering::Relaxed))
    }

    /// The pending gauge.
    pub fn pending(&self) -> u64 {
        self.pending.load(Ordering::Relaxed)
    }

    /// Appends the counters in Prometheus text format (`eds_flags_*`).
    pub fn render_prometheus(&self, out: &mut String) {
        out.push_str("# HELP eds_flags_published_total Flag events acknowledged by a sink.\n");
        out.push_str("# TYPE eds_flags_published_total counter\n");
        for s in &self.sinks {
            let _ = writeln!(
                out,
                "eds_flags_published_total{{sink=\"{}\"}} {}",
                s.name,
                s.published.load(Ordering::Relaxed)
            );
        }
        out.push_str("# HELP eds_flags_failed_total Failed flag publish attempts.\n");
        out.push_str("# TYPE eds_flags_failed_total counter\n");
        for s in &self.sinks {
            let _ = writeln!(
                out,
                "eds_flags_failed_total{{sink=\"{}\"}} {}",
                s.name,
                s.failed.load(Ordering::Relaxed)
            );
        }
        out.push_str(
            "# HELP eds_flags_pending Flags in the outbox not yet acknowledged by every sink.\n",
        );
        out.push_str("# TYPE eds_flags_pending gauge\n");
        let _ = writeln!(out, "eds_flags_pending {}", self.pending());
        out.push_str(
            "# HELP eds_flags_outbox_store_errors_total Store failures of the flag outbox.\n",
        );
        out.push_str("# TYPE eds_flags_outbox_store_errors_total counter\n");
        let _ = writeln!(
            out,
            "eds_flags_outbox_store_errors_total {}",
            self.store_errors.load(Ordering::Relaxed)
        );
    }
}

/// What one pass of [`Outbox::run_once`] did.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct DeliveryStats {
    /// Outbox entries looked at.
    pub scanned: usize,
    /// Sink deliveries made (acknowledged) in this pass.
    pub published: usize,
    /// Publish attempts that failed.
    pub failed: usize,
    /// (entry, sink) pairs not attempted because that sink already failed retriably in this
    /// pass.
    pub skipped: usize,
    /// Entries delivered to every sink and removed.
    pub completed: usize,
    /// Entries still waiting for at least one sink.
    pub pending: usize,
    /// Store failures and unreadable entries met (the entries stay).
    pub store_errors: usize,
    /// Entries skipped because another replica holds their lease (counted as pending).
    pub leased_elsewhere: usize,
    /// The last sink or store error of the pass, for logs.
    pub last_error: Option<String>,
}

/// The durable outbox and its publisher.
pub struct Outbox {
    store: Arc<dyn ObjectStore>,
    sinks: Vec<Arc<dyn FlagSink>>,
    wake: Notify,
    pass: tokio::sync::Mutex<()>,
    metrics: OutboxMetrics,
    /// This publisher's lease owner id (random, per process).
    owner: String,
    lease: Duration,
}

impl std::fmt::Debug for Outbox {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Outbox")
            .field("store", &self.store.backend())
            .field(
                "sinks",
                &self.sinks.iter().map(|s| s.name()).collect::<Vec<_>>(),
            )
            .field("pending", &self.metrics.pending())
            .finish()
    }
}

fn hash_of_key(key: &str) -> Option<[u8; 32]> {
    let hex = key.strip_prefix(layout::OUTBOX_PREFIX)?;
    if hex.len() != 64 || hex.bytes().any(|c| c.is_ascii_uppercase()) {
        return None;
    }
    let mut out = [0u8; 32];
    hex::decode_to_slice(hex, &mut out).ok()?;
    Some(out)
}

impl Outbox {
    /// An outbox in `store` publishing to `sinks`.
    ///
    /// # Panics
    /// When two sinks have the same name (their markers would be confused).
    pub fn new(store: Arc<dyn ObjectStore>, sinks: Vec<Arc<dyn FlagSink>>) -> Outbox {
        let names: Vec<&'static str> = sinks.iter().map(|s| s.name()).collect();
        let distinct: HashSet<_> = names.iter().collect();
        assert_eq!(
            distinct.len(),
            names.len(),
            "flag sink names must be distinct: {names:?}"
        );
        Outbox {
            store,
            sinks,
            wake: Notify::new(),
            pass: tokio::sync::Mutex::new(()),
            metrics: OutboxMetrics::new(&names),
            owner: owner_id(),
            lease: DEFAULT_LEASE,
        }
    }

    /// Sets the lease period (default [`DEFAULT_LEASE`]).
    pub fn with_lease(mut self, lease: Duration) -> Outbox {
        self.lease = lease;
        self
    }

    /// Takes the publishing lease of the entry `hash`: `Ok(Some(key))` when this publisher holds
    /// it now, `Ok(None)` when another holds a valid one.
    async fn acquire(&self, hash: &[u8; 32]) -> Result<Option<String>, StoreError> {
        let mut generations: Vec<u64> = self
            .store
            .list(&layout::lease_prefix(hash), None, PAGE)
            .await?
            .iter()
            .filter_map(|k| layout::record_seq(k))
            .collect();
        generations.sort_unstable();
        let generation = match generations.last() {
            None => 0,
            Some(&g) => {
                let key = layout::lease(hash, g);
                match self.store.get(&key).await? {
                    None => g + 1, // released just now
                    Some(body) => match serde_json::from_slice::<Lease>(&body) {
                        Ok(l) if l.expires_ms > now_ms() && l.owner == self.owner => {
                            return Ok(Some(key))
                        }
                        Ok(l) if l.expires_ms > now_ms() => return Ok(None),
                        _ => g + 1, // expired (its holder died) or unreadable
                    },
                }
            }
        };
        let key = layout::lease(hash, generation);
        let body = Lease {
            owner: self.owner.clone(),
            expires_ms: now_ms().saturating_add(self.lease.as_millis() as u64),
        };
        let body = serde_json::to_vec(&body).expect("a lease serializes");
        match self
            .store
            .put_if_absent(&key, Bytes::from(body), ObjectClass::State)
            .await?
        {
            PutOutcome::Created => {
                for g in generations {
                    self.store.delete_state(&layout::lease(hash, g)).await?;
                }
                Ok(Some(key))
            }
            PutOutcome::Exists => Ok(None),
        }
    }

    /// The counters.
    pub fn metrics(&self) -> &OutboxMetrics {
        &self.metrics
    }

    /// The sinks, in publishing order.
    pub fn sinks(&self) -> &[Arc<dyn FlagSink>] {
        &self.sinks
    }

    /// Writes the event's outbox entry (create-if-absent: enqueuing the same flag again is a
    /// no-op) and wakes the publisher. Once this returns `Ok` the flag will be delivered; the
    /// ingest path calls it before acknowledging the record.
    pub async fn enqueue(&self, e: &FlagEvent) -> Result<PutOutcome, StoreError> {
        let hash = e
            .record_hash_bytes()
            .ok_or_else(|| StoreError::InvalidKey(format!("outbox/{}", e.record_hash)))?;
        let outcome = self
            .store
            .put_if_absent(
                &layout::outbox(&hash),
                Bytes::from(e.to_json()),
                ObjectClass::State,
            )
            .await?;
        if outcome == PutOutcome::Created {
            self.metrics.pending.fetch_add(1, Ordering::Relaxed);
            // The control room's first sight of a flag, also where no sink is configured.
            tracing::info!(
                device = %e.device_id,
                sequence = e.sequence,
                class = e.class.as_deref().unwrap_or("-"),
                deviation_mm = e.deviation_mm.unwrap_or(f64::NAN),
                record_hash = %e.record_hash,
                "flag received"
            );
        }
        self.wake.notify_one();
        Ok(outcome)
    }

    /// Wakes the publisher without enqueuing (e.g. after a sink came back).
    pub fn wake(&self) {
        self.wake.notify_one();
    }

    /// One pass over the whole outbox. Sink failures are counted in the result, not returned:
    /// `Err` only when the outbox cannot be listed.
    pub async fn run_once(&self) -> Result<DeliveryStats, StoreError> {
        let _pass = self.pass.lock().await;
        self.metrics.passes.fetch_add(1, Ordering::Relaxed);
        let mut stats = DeliveryStats::default();
        if self.sinks.is_empty() {
            // Nothing can deliver: keep every entry for a replica that has sinks.
            return Ok(stats);
        }
        // Sinks that failed retriably in this pass: not tried again until the next pass.
        let mut down: HashSet<&'static str> = HashSet::new();
        let mut after: Option<String> = None;
        loop {
            let keys = match self
                .store
                .list(layout::OUTBOX_PREFIX, after.as_deref(), PAGE)
                .await
            {
                Ok(k) => k,
                Err(e) => {
                    self.metrics.store_errors.fetch_add(1, Ordering::Relaxed);
                    return Err(e);
                }
            };
            let full_page = keys.len() == PAGE;
            for key in &keys {
                stats.scanned += 1;
                if !self.deliver(key, &mut stats, &mut down).await {
                    stats.pending += 1;
                }
            }
            after = keys.last().cloned();
            if !full_page {
                break;
            }
        }
        self.metrics
            .pending
            .store(stats.pending as u64, Ordering::Relaxed);
        Ok(stats)
    }

    fn store_error(&self, stats: &mut DeliveryStats, what: String) {
        tracing::warn!(error = %what, "flag outbox");
        self.metrics.store_errors.fetch_add(1, Ordering::Relaxed);
        stats.store_errors += 1;
        stats.last_error = Some(what);
    }

    /// Delivers one entry to the sinks that lack it; true when the entry is done (removed, or
    /// removed already by another replica).
    async fn deliver(
        &self,
        key: &str,
        stats: &mut DeliveryStats,
        down: &mut HashSet<&'static str>,
    ) -> bool {
        let Some(hash) = hash_of_key(key) else {
            self.store_error(stats, format!("{key}: not an outbox key"));
            return false;
        };
        let lease = match self.acquire(&hash).await {
            Ok(Some(lease)) => lease,
            Ok(None) => {
                // Another replica is publishing it.
                stats.leased_elsewhere += 1;
                return false;
            }
            Err(e) => {
                self.store_error(stats, format!("lease of {key}: {e}"));
                return false;
            }
        };
        let done = self.deliver_leased(key, &hash, stats, down).await;
        if let Err(e) = self.store.delete_state(&lease).await {
            // It expires.
            self.store_error(stats, format!("{lease}: {e}"));
        }
        done
    }

    /// [`Outbox::deliver`] once the lease is held.
    async fn deliver_leased(
        &self,
        key: &str,
        hash: &[u8; 32],
        stats: &mut DeliveryStats,
        down: &mut HashSet<&'static str>,
    ) -> bool {
        let hash = *hash;
        let body = match self.store.get(key).await {
            Ok(Some(b)) => b,
            Ok(None) => return true,
            Err(e) => {
                self.store_error(stats, format!("{key}: {e}"));
                return false;
            }
        };
        let event = match FlagEvent::from_json(&body) {
            Ok(ev) => ev,
            Err(e) => {
                self.store_error(stats, format!("{key}: unreadable entry: {e}"));
                return false;
            }
        };
        let mut all = true;
        for (i, sink) in self.sinks.iter().enumerate() {
            let name = sink.name();
            let marker = layout::delivered(name, &hash);
            match self.store.exists(&marker).await {
                Ok(true) => continue,
                Ok(false) => {}
                Err(e) => {
                    self.store_error(stats, format!("{marker}: {e}"));
                    all = false;
                    continue;
                }
            }
            if down.contains(name) {
                stats.skipped += 1;
                all = false;
                continue;
            }
            let counters = &self.metrics.sinks[i];
            match sink.publish(&event).await {
                Ok(()) => {
                    counters.published.fetch_add(1, Ordering::Relaxed);
                    stats.published += 1;
                    if let Err(e) = self
                        .store
                        .put_if_absent(&marker, Bytes::new(), ObjectClass::State)
                        .await
                    {
                        // Delivered but not recorded: it will be sent again, which is allowed.
                        self.store_error(stats, format!("{marker}: {e}"));
                        all = false;
                    }
                }
                Err(e) => {
                    counters.failed.fetch_add(1, Ordering::Relaxed);
                    stats.failed += 1;
                    all = false;
                    if e.is_retriable() {
                        down.insert(name);
                        tracing::debug!(sink = name, key, error = %e, "flag publish failed, will retry");
                    } else {
                        tracing::error!(sink = name, key, error = %e, "flag publish refused, will retry");
                    }
                    stats.last_error = Some(format!("{name}: {e}"));
                }
            }
        }
        if !all {
            return false;
        }
        match self.store.delete_state(key).await {
            Ok(()) => {
                stats.completed += 1;
                true
            }
            Err(e) => {
                self.store_error(stats, format!("{key}: {e}"));
                false
            }
        }
    }

    /// Runs the publisher: a pass now, then on every wake-up ([`Outbox::enqueue`]) and at
    /// least every `interval` (less a random up to a quarter, so replicas spread out), which
    /// is the retry period while a sink is down.
    pub fn spawn(self: Arc<Self>, interval: Duration) -> JoinHandle<()> {
        let interval = interval.max(MIN_INTERVAL);
        tokio::spawn(async move {
            loop {
                match self.run_once().await {
                    Ok(s) if s.failed > 0 || s.store_errors > 0 => tracing::info!(
                        pending = s.pending,
                        failed = s.failed,
                        store_errors = s.store_errors,
                        last_error = s.last_error.as_deref().unwrap_or(""),
                        "flag outbox: pass incomplete, retrying"
                    ),
                    Ok(_) => {}
                    Err(e) => tracing::warn!(error = %e, "flag outbox: cannot list the outbox"),
                }
                tokio::select! {
                    _ = self.wake.notified() => {}
                    _ = tokio::time::sleep(jitter(interval, 0.25)) => {}
                }
            }
        })
    }
}

fn owner_id() -> String {
    use std::hash::{BuildHasher, Hasher};
    let mut h = std::collections::hash_map::RandomState::new().build_hasher();
    h.write_u128(
        std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |t| t.as_nanos()),
    );
    h.write_u32(std::process::id());
    format!("{:016x}-{}", h.finish(), std::process::id())
}

/// `d` shortened by a random fraction of at most `fraction` (0..=1).
pub(crate) fn jitter(d: Duration, fraction: f64) -> Duration {
    use std::hash::{BuildHasher, Hasher};
    let mut h = std::collections::hash_map::RandomState::new().build_hasher();
    h.write_u128(
        std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |t| t.as_nanos()),
    );
    let r = (h.finish() >> 11) as f64 / (1u64 << 53) as f64;
    d.mul_f64(1.0 - fraction.clamp(0.0, 1.0) * r)
}
