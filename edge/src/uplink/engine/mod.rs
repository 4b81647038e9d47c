//! The uplink loop (`eds sync`): reads what the ledger holds and the cloud lacks, hands it to
//! the [`Planner`] as work items, sends what the planner decides through a few worker threads
//! (the ingest API of `eds-cloud`, via [`Client`]), and feeds acknowledgements back.
//!
//! One pass:
//!
//! 1. **Snapshot.** Open the ledger briefly (another process may be appending), read the
//!    records the cloud may lack, the blob descriptors since the last receipt, the checkpoint.
//! 2. **Where the cloud is.** `GET …/head`; blobs of records the cloud already holds are probed
//!    (`GET /v1/blobs/{hash}`) before they are planned, so an acknowledged range is never sent
//!    again, not even after a restart.
//! 3. **Items.** Flag records the cloud does not hold yet become compact signed flag frames
//!    (class `flag-frame`, sent ahead of the chain, signed with the device key when one is
//!    given) and AIS beacons (class `beacon`, only AIS carries them); the rest of the chain
//!    becomes record batches sized to the link's chunk (class `record-headers`, each after the
//!    previous one); blobs become chunked items of their class, each after the batch holding
//!    its record.
//! 4. **Send.** Enough requests in flight to fill the link's round trip
//!    ([`requests_in_flight`], at least `workers`), one kept free for alerts so a flag
//!    never waits behind bulk. Transient failures (no answer, 5xx, a cut link) go back to the
//!    planner, which retries with jittered backoff; a refusal that retrying cannot fix
//!    (`equivocation`, a verification failure) stops the sync with that error.
//! 5. **Receipt.** When the cloud holds every record and blob, the ledger's checkpoint is
//!    countersigned and the receipt stored in the ledger ([`push::obtain_receipt`]).
//!
//! With `watch`, the loop keeps running: it re-reads the ledger every `refresh` for new records
//! and the link source every `link_poll` (a dock event switches the planner to the new profile
//! mid-blob), and takes a receipt whenever it has caught up.

mod answers;
mod items;
mod report;
mod run;
#[cfg(test)]
mod tests;
mod work;

use std::path::PathBuf;
use std::sync::atomic::AtomicBool;
use std::sync::mpsc;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use ed25519_dalek::SigningKey;

use super::clock::{Clock, Now, SystemClock};
use super::link_state::{LinkReading, LinkSource, LinkWatcher};
use super::planner::Planner;
use super::profile::{LinkProfile, Profiles};
use super::retry::RetryPolicy;
use super::status::{now_ms, utc_day, SyncState};
use super::wake::LedgerWatch;
use crate::ledger::{Ledger, LedgerError};
use crate::push::client::{Client, ClientError, ClientOptions, RetryPolicy as HttpRetry};
use crate::push::PushError;

pub use report::{ClassCounters, ProgressLine, SyncEvent, SyncReport};
use run::Run;
use work::{run_job, Clients, Done, Job};

/// How the engine reaches the ledger.
#[derive(Debug, Clone)]
pub enum LedgerAccess {
    /// Open it by path for each snapshot and close it again, so another process (the
    /// recorder, `eds ledger append`) can append in between.
    Path(PathBuf),
    /// A ledger this process keeps open (the recorder and the uplink in one process).
    Shared(Arc<Ledger>),
}

impl LedgerAccess {
    fn dir(&self) -> PathBuf {
        match self {
            LedgerAccess::Path(p) => p.clone(),
            LedgerAccess::Shared(l) => l.path().to_owned(),
        }
    }

    fn with<T>(&self, f: impl FnOnce(&Ledger) -> Result<T, SyncError>) -> Result<T, SyncError> {
        match self {
            LedgerAccess::Path(p) => {
                let ledger = Ledger::open_existing(p)?;
                f(&ledger)
            }
            LedgerAccess::Shared(l) => f(l),
        }
    }
}

/// Settings of a sync.
#[derive(Debug, Clone)]
pub struct SyncOptions {
    /// Base URL of the ingest.
    pub url: String,
    /// Where the current link is read from.
    pub link: LinkSource,
    /// Link profiles (built in, with overrides).
    pub profiles: Profiles,
    /// The device's secret key, to sign compact flag frames (without it flags travel only in
    /// the chain).
    pub key: Option<SigningKey>,
    /// Keep running: follow new records and link changes.
    pub watch: bool,
    /// How often to look for new records while watching.
    pub refresh: Duration,
    /// How often to re-read the link source.
    pub link_poll: Duration,
    /// Requests in flight at least (more on links with a large bandwidth-delay product; one
    /// is kept for alerts).
    pub workers: usize,
    /// Records per batch at most (batches are also cut at the link's chunk size).
    pub max_batch_records: usize,
    /// Progress events at most this often.
    pub progress_every: Duration,
    /// Retry policy of the planner.
    pub retry: RetryPolicy,
    /// Set to stop a watching sync (it finishes the requests in flight and saves its state).
    pub stop: Option<Arc<AtomicBool>>,
    /// Without `watch`: give up when the link has been down (or nothing could be sent) this long.
    pub give_up_after: Duration,
    /// Cloud keys a receipt must be countersigned by (empty: any valid countersignature).
    pub trusted_cloud_keys: Vec<ed25519_dalek::VerifyingKey>,
    /// How record batches and chunks are acknowledged.
    pub acks: AckMode,
    /// Bearer token for the ingest's read routes (head, blob status) under scoped access.
    pub token: Option<String>,
    /// TLS: CA and client certificate ([`crate::push::client::tls_config`]).
    pub tls: Option<Arc<rustls::ClientConfig>>,
}

/// How the cloud acknowledges record batches and chunks (docs/formats.md §3.1–3.2).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum AckMode {
    /// Compact binary on links slower than [`COMPACT_BELOW_BYTES_PER_S`], JSON on faster ones.
    #[default]
    Auto,
    /// Always JSON (readable, for debugging).
    Json,
    /// Always compact binary.
    Compact,
}

/// Below this shaped rate (bytes/s) `AckMode::Auto` asks for compact acknowledgements: a JSON
/// answer to a record batch is ~100 bytes per record, a fifth of the upstream bytes on VDES.
pub const COMPACT_BELOW_BYTES_PER_S: f64 = 1_000_000.0;

impl AckMode {
    /// Whether to ask for compact acknowledgements on `link`.
    pub fn compact_on(self, link: &LinkProfile) -> bool {
        match self {
            AckMode::Auto => link.shaped_rate_bytes_per_s() < COMPACT_BELOW_BYTES_PER_S,
            AckMode::Json => false,
            AckMode::Compact => true,
        }
    }
}

impl SyncOptions {
    /// Defaults for `url` over `link`.
    pub fn new(url: impl Into<String>, link: LinkSource) -> Self {
        SyncOptions {
            url: url.into(),
            link,
            profiles: Profiles::builtin(),
            key: None,
            watch: false,
            refresh: Duration::from_secs(1),
            link_poll: Duration::from_millis(500),
            workers: 2,
            max_batch_records: 500,
            progress_every: Duration::from_secs(1),
            // A cut radio link comes back within seconds: retry soon, never give up.
            retry: RetryPolicy {
                min_delay: Duration::from_millis(250),
                max_delay: Duration::from_secs(10),
                ..RetryPolicy::default()
            },
            stop: None,
            give_up_after: Duration::from_secs(600),
            trusted_cloud_keys: Vec::new(),
            acks: AckMode::Auto,
            token: None,
            tls: None,
        }
    }
}

/// Why a sync stopped early.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum SyncError {
    /// The ledger could not be read.
    #[error(transparent)]
    Ledger(#[from] LedgerError),
    /// The cloud refused something that retrying will not fix.
    #[error("the cloud refused {what}: {source}")]
    Refused {
        /// What was being sent.
        what: String,
        /// The refusal.
        source: ClientError,
    },
    /// Pushing helpers (receipt) failed.
    #[error(transparent)]
    Push(#[from] PushError),
    /// The link stayed down (or unusable) past `give_up_after`.
    #[error("gave up: {0}")]
    GaveUp(String),
    /// A configuration or local problem.
    #[error("{0}")]
    Local(String),
}

impl SyncError {
    /// Stable code.
    pub fn code(&self) -> String {
        match self {
            SyncError::Ledger(e) => e.code().to_owned(),
            SyncError::Refused {
                source: ClientError::Tls { .. },
                ..
            } => "tls".into(),
            SyncError::Refused { source, .. } => source.code().unwrap_or("refused").to_owned(),
            SyncError::Push(e) => e.code(),
            SyncError::GaveUp(_) => "gave_up".into(),
            SyncError::Local(_) => "local".into(),
        }
    }

    /// Whether the cloud refused (exit 1) rather than the sync could not run (exit 2).
    pub fn is_refusal(&self) -> bool {
        let tls = matches!(
            self,
            SyncError::Refused {
                source: ClientError::Tls { .. },
                ..
            }
        );
        (matches!(self, SyncError::Refused { .. }) && !tls)
            || matches!(self, SyncError::Push(e) if e.refusal().is_some())
    }
}

/// The uplink engine. Create it with [`Engine::new`], run it with [`Engine::run`].
#[derive(Debug)]
pub struct Engine {
    access: LedgerAccess,
    options: SyncOptions,
    client: Client,
    /// The same asking for compact acknowledgements.
    compact_client: Client,
    /// Head requests with short timeouts: the first contact, and noticing that a link is back.
    probe_client: Client,
    clock: Arc<dyn Clock>,
}

impl Engine {
    /// An engine over `access` with `options`.
    pub fn new(access: LedgerAccess, options: SyncOptions) -> Result<Self, SyncError> {
        // One attempt per request: the planner retries, with its own backoff.
        let make = |o: ClientOptions| {
            Client::new(
                &options.url,
                ClientOptions {
                    retry: HttpRetry {
                        attempts: 1,
                        ..HttpRetry::default()
                    },
                    bearer: options.token.clone(),
                    tls: options.tls.clone(),
                    ..o
                },
            )
            .map_err(|e| SyncError::Local(e.to_string()))
        };
        let client = make(ClientOptions::default())?;
        let compact_client = make(ClientOptions {
            compact_acks: true,
            ..ClientOptions::default()
        })?;
        let probe_client = make(ClientOptions {
            connect_timeout: PROBE_CONNECT_TIMEOUT,
            read_timeout: PROBE_READ_TIMEOUT,
            ..ClientOptions::default()
        })?;
        Ok(Engine {
            access,
            options,
            client,
            compact_client,
            probe_client,
            clock: Arc::new(SystemClock::new()),
        })
    }

    /// The profile a reading names (with its rate override); `Err` names an unknown profile.
    fn profile_for(&self, reading: &LinkReading) -> Result<Option<LinkProfile>, String> {
        let Some(name) = &reading.profile else {
            return Ok(None);
        };
        let mut p = self.options.profiles.get(name).cloned().ok_or_else(|| {
            format!(
                "link {name:?} is not a known profile (known: {})",
                self.options.profiles.names().collect::<Vec<_>>().join(", ")
            )
        })?;
        if let Some(r) = reading.rate_bps {
            p.rate_bps = r;
        }
        Ok(Some(p))
    }

    /// Runs the sync (one pass, or until stopped with `watch`).
    pub fn run(&self, events: &mut dyn FnMut(&SyncEvent)) -> Result<SyncReport, SyncError> {
        let started = Instant::now();
        let db = self.access.dir();
        let mut state = SyncState::load(&db).map_err(SyncError::Local)?;
        let mut report = SyncReport::default();
        let result = self.run_inner(&mut state, &mut report, started, events);
        report.elapsed_ms = started.elapsed().as_millis() as u64;
        state.updated_ms = now_ms();
        state.last_error = result.as_ref().err().map(|e| e.to_string());
        state.complete = result.is_ok() && report.complete;
        state.save(&db).map_err(SyncError::Local)?;
        result.map(|()| report)
    }

    fn now(&self) -> Now {
        self.clock.now()
    }

    fn run_inner(
        &self,
        state: &mut SyncState,
        report: &mut SyncReport,
        started: Instant,
        events: &mut dyn FnMut(&SyncEvent),
    ) -> Result<(), SyncError> {
        let opts = &self.options;
        let mut watcher = LinkWatcher::new(opts.link.clone(), opts.link_poll);
        let mut reading = watcher.current().clone();
        let profile = match self.profile_for(&reading) {
            Ok(p) => p,
            Err(problem) if matches!(opts.link, LinkSource::Fixed(_)) => {
                return Err(SyncError::Local(problem))
            }
            Err(problem) => {
                reading = LinkReading::down(problem);
                None
            }
        };
        events(&SyncEvent::Link(reading.clone()));
        state.link = reading.describe();
        let fallback = LinkProfile::builtin("ethernet").expect("built-in profile");
        let mut planner = Planner::new(
            profile.clone().unwrap_or_else(|| fallback.clone()),
            opts.retry,
        );
        if let Some(p) = &profile {
            report.links.push(p.name.clone());
            let now = self.now();
            planner.set_budget_used(
                now.wall.utc_day(),
                state.sent_on(&utc_day(now.wall.0), &p.name),
            );
        }

        // Workers.
        let workers = MAX_WORKERS.max(opts.workers);
        let (job_tx, job_rx) = mpsc::channel::<Job>();
        let job_rx = Arc::new(Mutex::new(job_rx));
        let (done_tx, done_rx) = mpsc::channel::<Done>();
        let device_cell: Arc<Mutex<String>> = Arc::new(Mutex::new(String::new()));
        let clients = Clients {
            payload: self.client.clone(),
            compact: self.compact_client.clone(),
            probe: self.probe_client.clone(),
        };
        // New records wake the loop at once (with `watch`; otherwise one pass is planned).
        let _ledger_watch = if opts.watch {
            let tx = Mutex::new(done_tx.clone());
            LedgerWatch::start(&self.access.dir(), move || {
                let _ = tx.lock().expect("wake sender").send(Done::LedgerChanged);
            })
        } else {
            None
        };

        std::thread::scope(|scope| -> Result<(), SyncError> {
            for _ in 0..workers {
                let job_rx = job_rx.clone();
                let done_tx = done_tx.clone();
                let clients = clients.clone();
                let device_cell = device_cell.clone();
                scope.spawn(move || loop {
                    let job = match job_rx.lock().expect("job queue").recv() {
                        Ok(j) => j,
                        Err(_) => return,
                    };
                    let device = device_cell.lock().expect("device").clone();
                    if done_tx.send(run_job(&clients, &device, job)).is_err() {
                        return;
                    }
                });
            }
            drop(done_tx);
            let mut run = Run::new(self, planner, profile, state, report, started);
            let set_device = |d: &str| *device_cell.lock().expect("device") = d.to_owned();
            let result = run.main_loop(&mut watcher, &job_tx, &done_rx, &set_device, events);
            drop(job_tx);
            // Drain what is still in flight so that its acknowledgements are not lost.
            while run.busy() > 0 {
                match done_rx.recv_timeout(Duration::from_secs(60)) {
                    Ok(done) => {
                        let _ = run.on_done(done, events);
                    }
                    Err(_) => break,
                }
            }
            run.save_progress();
            result
        })
    }
}

/// Connect timeout of head requests (a geostationary round trip is under 1 s; a link that does
/// not connect in this is down for the uplink's purpose).
const PROBE_CONNECT_TIMEOUT: Duration = Duration::from_secs(4);

/// Answer timeout of head requests.
const PROBE_READ_TIMEOUT: Duration = Duration::from_secs(8);

/// Worker threads started (the link decides how many are used at a time).
const MAX_WORKERS: usize = 16;

/// Requests in flight at most on `link`: enough chunks to cover a round trip of the link
/// (bandwidth-delay product) plus one, and one kept for alerts; no more, since bytes queued
/// beyond the round trip only wait in buffers and are lost when the link is cut. At least
/// `configured` (default 2), otherwise at most [`MAX_WORKERS`].
pub fn requests_in_flight(link: &LinkProfile, configured: usize) -> usize {
    let rtt_s = 2.0 * f64::from(link.latency_ms) / 1000.0;
    let bdp = link.shaped_rate_bytes_per_s() * rtt_s;
    let chunks = (bdp / link.chunk_bytes.max(1) as f64).ceil() as usize;
    (chunks + 2).clamp(2, MAX_WORKERS).max(configured)
}
