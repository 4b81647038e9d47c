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

use std::collections::{BTreeMap, HashMap, HashSet};
use std::io::{Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use ed25519_dalek::SigningKey;
use eds_proto::frames::BeaconAlert;
use eds_proto::record::{Hash, Record, RecordKind};
use eds_proto::stream;
use eds_shared::frames::{beacon_from_record, flag_frame_from_record, sign_flag_frame};
use eds_shared::sign::record_hash;
use serde::Serialize;

use super::clock::{Clock, Now, SystemClock};
use super::link_state::{LinkReading, LinkSource, LinkWatcher};
use super::planner::{Class, Decision, Item, ItemId, Planner};
use super::profile::{LinkProfile, Profiles};
use super::retry::RetryPolicy;
use super::status::{now_ms, utc_day, ClassProgress, SyncState};
use crate::ledger::{Ledger, LedgerError};
use crate::push::client::{
    BatchOutcome, BlobStatus, Client, ClientError, ClientOptions, RetryPolicy as HttpRetry,
};
use crate::push::{self, PushError, ReceiptSummary};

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
            SyncError::Refused { source, .. } => source.code().unwrap_or("refused").to_owned(),
            SyncError::Push(e) => e.code(),
            SyncError::GaveUp(_) => "gave_up".into(),
            SyncError::Local(_) => "local".into(),
        }
    }

    /// Whether the cloud refused (exit 1) rather than the sync could not run (exit 2).
    pub fn is_refusal(&self) -> bool {
        matches!(self, SyncError::Refused { .. })
            || matches!(self, SyncError::Push(e) if e.refusal().is_some())
    }
}

/// Counters of one class.
#[derive(Debug, Clone, Default, Serialize, PartialEq, Eq)]
pub struct ClassCounters {
    /// Items completed in this run.
    pub items_done: u64,
    /// Payload bytes handed to the network.
    pub bytes_sent: u64,
    /// Payload bytes the cloud acknowledged for the first time.
    pub bytes_acked: u64,
    /// Payload bytes sent whose request failed (in flight when the link broke).
    pub bytes_failed: u64,
    /// Of those, bytes the cloud kept from cut chunks (acknowledged by the status asked after
    /// the failure, so never sent again).
    pub bytes_salvaged: u64,
    /// Wall time of the first acknowledgement in this run, ms since the start.
    pub first_ack_ms: Option<u64>,
    /// Wall time of the last acknowledgement, ms since the start.
    pub last_ack_ms: Option<u64>,
}

/// What a sync did.
#[derive(Debug, Clone, Default, Serialize)]
pub struct SyncReport {
    /// Device id.
    pub device_id: String,
    /// Records in the ledger at the last snapshot.
    pub ledger_records: u64,
    /// Records the cloud held when the sync started.
    pub cloud_records_before: u64,
    /// Records the cloud holds now (as far as this sync knows).
    pub cloud_records: u64,
    /// Per class, by class name.
    pub classes: BTreeMap<String, ClassCounters>,
    /// Requests that failed and were retried.
    pub failures: u64,
    /// Link changes seen.
    pub link_changes: u64,
    /// The links used, in order.
    pub links: Vec<String>,
    /// Milliseconds from start to the end.
    pub elapsed_ms: u64,
    /// The receipt stored, if one was.
    pub receipt: Option<ReceiptSummary>,
    /// Whether everything the links carried was acknowledged and receipted.
    pub complete: bool,
    /// What is left, when not complete (a class the link does not carry, the budget).
    pub held: Option<String>,
}

impl SyncReport {
    /// Sums over all classes: (sent, acked, failed).
    pub fn totals(&self) -> (u64, u64, u64) {
        self.classes.values().fold((0, 0, 0), |(s, a, f), c| {
            (s + c.bytes_sent, a + c.bytes_acked, f + c.bytes_failed)
        })
    }
}

/// Progress, reported as it happens.
#[derive(Debug, Clone)]
#[non_exhaustive]
pub enum SyncEvent {
    /// The link as read now (at start and on every change).
    Link(LinkReading),
    /// The cloud's head is known.
    Start {
        /// Records the cloud holds.
        cloud_records: u64,
        /// Records in the ledger.
        ledger_records: u64,
    },
    /// Periodic progress: bytes, rate, ETA per class.
    Progress(ProgressLine),
    /// A flag frame was acknowledged.
    FlagFrame {
        /// Sequence of the flag record.
        sequence: u64,
        /// `queued` or `duplicate`.
        status: String,
    },
    /// A request failed and will be retried.
    Retry {
        /// What failed.
        what: String,
        /// The error.
        error: String,
    },
    /// A receipt was stored.
    Receipt(ReceiptSummary),
}

/// One progress line.
#[derive(Debug, Clone, Serialize)]
pub struct ProgressLine {
    /// The current link.
    pub link: String,
    /// Shaped rate of the link, bytes/s.
    pub shaped_rate_bytes_per_s: f64,
    /// Acknowledged payload bytes per second since the start.
    pub goodput_bytes_per_s: f64,
    /// Per class.
    pub classes: BTreeMap<String, ClassProgress>,
    /// Why nothing is moving, if so.
    pub blocked: Option<String>,
}

impl ProgressLine {
    /// A line a person can read.
    pub fn human(&self) -> String {
        let mut parts = vec![format!(
            "[{} {:.1} kB/s shaped, {:.1} kB/s goodput]",
            self.link,
            self.shaped_rate_bytes_per_s / 1000.0,
            self.goodput_bytes_per_s / 1000.0
        )];
        for (name, c) in &self.classes {
            if c.pending_bytes == 0 && c.acked_bytes == 0 {
                continue;
            }
            let eta = match (c.carried, c.eta_s) {
                (false, _) if c.pending_bytes > 0 => " held (link does not carry it)".to_owned(),
                (_, Some(s)) if c.pending_bytes > 0 => format!(" ETA {}", fmt_secs(s)),
                _ => String::new(),
            };
            parts.push(format!(
                "{name} {} sent, {} left{eta}",
                fmt_bytes(c.acked_bytes),
                fmt_bytes(c.pending_bytes)
            ));
        }
        if let Some(b) = &self.blocked {
            parts.push(format!("({b})"));
        }
        parts.join(" · ")
    }
}

fn fmt_bytes(n: u64) -> String {
    match n {
        0..=9_999 => format!("{n} B"),
        10_000..=9_999_999 => format!("{:.1} kB", n as f64 / 1e3),
        _ => format!("{:.1} MB", n as f64 / 1e6),
    }
}

fn fmt_secs(s: f64) -> String {
    if s < 120.0 {
        format!("{s:.0} s")
    } else if s < 7200.0 {
        format!("{:.0} min", s / 60.0)
    } else {
        format!("{:.1} h", s / 3600.0)
    }
}

/// What an item is, beyond what the planner knows.
#[derive(Debug, Clone)]
enum Work {
    Frame {
        seq: u64,
        bytes: Arc<Vec<u8>>,
    },
    Beacon {
        seq: u64,
        bytes: Arc<Vec<u8>>,
    },
    Records {
        first: u64,
        hashes: Vec<String>,
        stream: Arc<Vec<u8>>,
    },
    Blob {
        hash: Hash,
        length: u64,
        path: PathBuf,
    },
}

enum Job {
    Send {
        id: ItemId,
        work: Work,
        offset: u64,
        len: u64,
    },
    /// Asks what the cloud holds of a blob: before planning it (`item: None`), or after one of
    /// its chunks failed (the cloud keeps what arrived of a cut chunk).
    Probe { hash: Hash, item: Option<ItemId> },
}

enum Done {
    Sent {
        id: ItemId,
        offset: u64,
        len: u64,
        result: Result<Answer, ClientError>,
    },
    Probed {
        hash: Hash,
        item: Option<ItemId>,
        result: Result<BlobStatus, ClientError>,
    },
}

enum Answer {
    Frame(String),
    Beacon,
    Records(BatchOutcome),
    Chunk(BlobStatus),
}

/// A blob waiting to be planned.
#[derive(Debug, Clone)]
struct BlobInfo {
    seq: u64,
    class: Class,
    length: u64,
    path: PathBuf,
}

/// The snapshot of the ledger one pass works from.
struct Snapshot {
    device: String,
    len: u64,
    receipt_size: u64,
    /// Records from `base` on.
    base: u64,
    records: Vec<Vec<u8>>,
}

fn read_snapshot(ledger: &Ledger, base: u64) -> Result<Snapshot, SyncError> {
    let len = ledger.durable_len()?;
    let device = ledger
        .device_id()?
        .ok_or_else(|| SyncError::Local("the ledger is empty: nothing to sync".into()))?
        .as_str()
        .to_owned();
    let receipt_size = push::last_receipt_size(ledger, len)?;
    let base = base.min(len);
    let mut records = Vec::with_capacity((len - base) as usize);
    for item in ledger.range(base..len) {
        records.push(item?.1.to_vec());
    }
    Ok(Snapshot {
        device,
        len,
        receipt_size,
        base,
        records,
    })
}

fn decode(bytes: &[u8], seq: u64) -> Result<Record, SyncError> {
    Record::decode(bytes)
        .map(|(r, _)| r)
        .map_err(|e| SyncError::Local(format!("ledger record {seq} does not decode: {e}")))
}

fn read_range(path: &Path, offset: u64, len: u64) -> std::io::Result<Vec<u8>> {
    let mut f = std::fs::File::open(path)?;
    f.seek(SeekFrom::Start(offset))?;
    let mut buf = vec![0u8; len as usize];
    f.read_exact(&mut buf)?;
    Ok(buf)
}

fn run_job(client: &Client, device: &str, job: Job) -> Done {
    match job {
        Job::Probe { hash, item } => Done::Probed {
            hash,
            item,
            result: client.blob_status(&hash),
        },
        Job::Send {
            id,
            work,
            offset,
            len,
        } => {
            let result = match work {
                Work::Frame { bytes, .. } => client
                    .post_flag_frame(device, &bytes)
                    .map(|a| Answer::Frame(a.status)),
                Work::Beacon { bytes, .. } => client.post_beacons(&bytes).map(|_| Answer::Beacon),
                Work::Records { stream, .. } => {
                    client.submit_records(device, &stream).map(Answer::Records)
                }
                Work::Blob { hash, path, .. } => match read_range(&path, offset, len) {
                    Ok(chunk) => client.put_chunk(&hash, offset, &chunk).map(Answer::Chunk),
                    Err(e) => Err(ClientError::Protocol {
                        method: "PUT",
                        url: format!("blob file {}", path.display()),
                        message: format!("reading bytes {offset}..{}: {e}", offset + len),
                    }),
                },
            };
            Done::Sent {
                id,
                offset,
                len,
                result,
            }
        }
    }
}

/// Whether a failed request is worth retrying.
fn transient(e: &ClientError) -> bool {
    match e {
        ClientError::Unreachable { .. } | ClientError::Server { .. } => true,
        // A blob whose record is not stored yet (a batch still in flight on another
        // connection), or a chunk of an upload another replica discarded.
        ClientError::Refused(r) => matches!(
            r.code.as_deref(),
            Some("blob_not_referenced" | "blob_hash_mismatch" | "storage_unavailable")
        ),
        _ => false,
    }
}

/// The uplink engine. Create it with [`Engine::new`], run it with [`Engine::run`].
#[derive(Debug)]
pub struct Engine {
    access: LedgerAccess,
    options: SyncOptions,
    client: Client,
    clock: Arc<dyn Clock>,
}

impl Engine {
    /// An engine over `access` with `options`.
    pub fn new(access: LedgerAccess, options: SyncOptions) -> Result<Self, SyncError> {
        let client = Client::new(
            &options.url,
            ClientOptions {
                retry: HttpRetry {
                    attempts: 1,
                    ..HttpRetry::default()
                },
                ..ClientOptions::default()
            },
        )
        .map_err(|e| SyncError::Local(e.to_string()))?;
        Ok(Engine {
            access,
            options,
            client,
            clock: Arc::new(SystemClock::new()),
        })
    }

    fn profile_for(&self, reading: &LinkReading) -> Result<Option<LinkProfile>, SyncError> {
        let Some(name) = &reading.profile else {
            return Ok(None);
        };
        let mut p = self.options.profiles.get(name).cloned().ok_or_else(|| {
            SyncError::Local(format!(
                "link {name:?} is not a known profile (known: {})",
                self.options.profiles.names().collect::<Vec<_>>().join(", ")
            ))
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

    #[allow(clippy::too_many_lines)]
    fn run_inner(
        &self,
        state: &mut SyncState,
        report: &mut SyncReport,
        started: Instant,
        events: &mut dyn FnMut(&SyncEvent),
    ) -> Result<(), SyncError> {
        let opts = &self.options;
        let mut watcher = LinkWatcher::new(opts.link.clone(), opts.link_poll);
        events(&SyncEvent::Link(watcher.current().clone()));
        let mut profile = self.profile_for(watcher.current())?;
        let fallback = LinkProfile::builtin("ethernet").expect("built-in profile");
        let mut planner = Planner::new(
            profile.clone().unwrap_or_else(|| fallback.clone()),
            opts.retry,
        );
        if let Some(p) = &profile {
            report.links.push(p.name.clone());
            state.link = watcher.current().describe();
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

        std::thread::scope(|scope| -> Result<(), SyncError> {
            for _ in 0..workers {
                let job_rx = job_rx.clone();
                let done_tx = done_tx.clone();
                let client = self.client.clone();
                let device_cell = device_cell.clone();
                scope.spawn(move || loop {
                    let job = match job_rx.lock().expect("job queue").recv() {
                        Ok(j) => j,
                        Err(_) => return,
                    };
                    let device = device_cell.lock().expect("device").clone();
                    if done_tx.send(run_job(&client, &device, job)).is_err() {
                        return;
                    }
                });
            }
            drop(done_tx);
            let mut run = Run {
                engine: self,
                planner,
                state,
                report,
                started,
                works: HashMap::new(),
                next_id: 1,
                cloud_next: 0,
                ledger_len: 0,
                device: String::new(),
                record_items: BTreeMap::new(),
                last_record_item: None,
                planned_until: 0,
                blobs_known: HashSet::new(),
                blob_waiting: HashMap::new(),
                probes: Vec::new(),
                probes_in_flight: 0,
                in_flight: 0,
                alerts_in_flight: 0,
                receipt_size: 0,
                snapshot_len_at_receipt: None,
                unsent_flags: BTreeMap::new(),
                beacons_queued: HashSet::new(),
                link_failing: false,
            };
            let result = run.main_loop(
                &mut watcher,
                &mut profile,
                &job_tx,
                &done_rx,
                &device_cell,
                events,
            );
            drop(job_tx);
            // Drain what is still in flight so that its acknowledgements are not lost.
            while run.in_flight + run.probes_in_flight > 0 {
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

/// The state of one run.
struct Run<'a> {
    engine: &'a Engine,
    planner: Planner,
    state: &'a mut SyncState,
    report: &'a mut SyncReport,
    started: Instant,
    works: HashMap<ItemId, Work>,
    next_id: ItemId,
    /// Records the cloud holds (as far as known).
    cloud_next: u64,
    ledger_len: u64,
    device: String,
    /// Record batch items by first sequence.
    record_items: BTreeMap<u64, ItemId>,
    last_record_item: Option<ItemId>,
    /// Records up to here are planned (or stored).
    planned_until: u64,
    blobs_known: HashSet<Hash>,
    /// Blobs whose status is being probed before they are planned.
    blob_waiting: HashMap<Hash, BlobInfo>,
    /// Blob status requests to send: `(hash, item, not before)`.
    probes: Vec<(Hash, Option<ItemId>, Instant)>,
    probes_in_flight: usize,
    in_flight: usize,
    alerts_in_flight: usize,
    receipt_size: u64,
    snapshot_len_at_receipt: Option<u64>,
    /// Flag records the cloud does not hold yet (for beacons when an AIS link comes up).
    unsent_flags: BTreeMap<u64, (Record, Hash)>,
    beacons_queued: HashSet<u64>,
    /// Set by a transient failure, cleared by the next answer.
    link_failing: bool,
}

impl Run<'_> {
    fn elapsed_ms(&self) -> u64 {
        self.started.elapsed().as_millis() as u64
    }

    fn counters(&mut self, class: Class) -> &mut ClassCounters {
        self.report
            .classes
            .entry(class.as_str().to_owned())
            .or_default()
    }

    fn new_id(&mut self) -> ItemId {
        let id = self.next_id;
        self.next_id += 1;
        id
    }

    /// Reads the ledger and the cloud's head; adds what is new to the planner.
    fn refresh(
        &mut self,
        first: bool,
        events: &mut dyn FnMut(&SyncEvent),
    ) -> Result<(), SyncError> {
        let snap = if first {
            let (device, receipt_size) = self.engine.access.with(|l| {
                let len = l.durable_len()?;
                let device = l.device_id()?.ok_or_else(|| {
                    SyncError::Local("the ledger is empty: nothing to sync".into())
                })?;
                Ok((device.as_str().to_owned(), push::last_receipt_size(l, len)?))
            })?;
            let head = match self.engine.client.head(&device) {
                Ok(h) => h,
                Err(e) if transient(&e) => {
                    return Err(SyncError::GaveUp(format!("the cloud does not answer: {e}")))
                }
                Err(e) => {
                    return Err(SyncError::Refused {
                        what: "the head request".into(),
                        source: e,
                    })
                }
            };
            // Read from the last receipt (blobs since then are checked) or from the cloud's
            // head (records to send), whichever is earlier; include the head record to compare.
            let base = head.as_ref().map_or(0, |h| h.sequence).min(receipt_size);
            let snap = self.engine.access.with(|l| read_snapshot(l, base))?;
            self.device = snap.device.clone();
            self.report.device_id = snap.device.clone();
            self.state.device_id = snap.device.clone();
            self.state.url = self.engine.options.url.clone();
            self.cloud_next = match &head {
                None => 0,
                Some(h) if h.records > snap.len => {
                    return Err(SyncError::Local(format!(
                        "the cloud holds {} records of {}, the ledger only {}: another ledger signs as this device",
                        h.records, snap.device, snap.len
                    )))
                }
                Some(h) => {
                    let ours = snap
                        .records
                        .get(h.sequence.saturating_sub(snap.base) as usize)
                        .map(|b| hex::encode(record_hash(b)));
                    if ours.as_deref() == Some(h.record_hash.as_str()) {
                        h.records
                    } else {
                        // The cloud holds another record there: send ours so that it answers
                        // with its equivocation refusal (and keeps the evidence).
                        h.sequence
                    }
                }
            };
            self.report.cloud_records_before = self.cloud_next;
            self.report.cloud_records = self.cloud_next;
            self.receipt_size = snap.receipt_size;
            self.state.receipt_size = snap.receipt_size;
            self.planned_until = self.cloud_next;
            self.state.prune(self.cloud_next);
            events(&SyncEvent::Start {
                cloud_records: self.cloud_next,
                ledger_records: snap.len,
            });
            snap
        } else {
            let from = self.planned_until;
            self.engine.access.with(|l| read_snapshot(l, from))?
        };
        self.ledger_len = snap.len;
        self.report.ledger_records = snap.len;
        self.state.ledger_records = snap.len;
        let profile = self.planner.profile().clone();
        // A record batch goes whole and batches go one after the other (the cloud takes the
        // chain in order), so a batch should cover about two round trips of the link to keep
        // it busy, and no more than a chunk-sized piece on links whose chunks are larger.
        let rtt_s = 2.0 * f64::from(profile.latency_ms) / 1000.0;
        let two_rtt = (profile.shaped_rate_bytes_per_s() * 2.0 * rtt_s) as usize;
        let batch_bytes = profile
            .chunk_bytes
            .max(two_rtt)
            .clamp(1024, push::MAX_BATCH_BYTES);
        let mut seq = snap.base;
        let mut batch: Vec<(u64, Vec<u8>)> = Vec::new();
        let mut batch_size = stream::STREAM_MAGIC.len();
        let mut new_blobs: Vec<(Hash, BlobInfo)> = Vec::new();
        for bytes in &snap.records {
            let record = decode(bytes, seq)?;
            let hash = record_hash(bytes);
            let unsent = seq >= self.cloud_next;
            let new_to_plan = seq >= self.planned_until;
            if unsent && new_to_plan && record.body.kind == RecordKind::Flag {
                self.add_alerts(&record, &hash, seq);
            }
            if unsent && new_to_plan {
                if !batch.is_empty()
                    && (batch.len() >= self.engine.options.max_batch_records
                        || batch_size + 4 + bytes.len() > batch_bytes)
                {
                    self.flush_batch(&mut batch);
                    batch_size = stream::STREAM_MAGIC.len();
                }
                batch_size += 4 + bytes.len();
                batch.push((seq, bytes.clone()));
            }
            // Blobs of every record since the last receipt.
            if seq >= snap.base && (first || new_to_plan) {
                for b in &record.body.blobs {
                    if !self.blobs_known.insert(b.blake3) {
                        continue;
                    }
                    let path = self.engine.access.dir();
                    let info = BlobInfo {
                        seq,
                        class: Class::of_blob(b.name.as_str(), b.media_type.as_str()),
                        length: b.length,
                        path: crate::ledger::blobs::object_path(&path, &b.blake3),
                    };
                    if seq < self.cloud_next {
                        // The cloud holds the record: ask what it has of the blob first.
                        self.blob_waiting.insert(b.blake3, info);
                        self.probes.push((b.blake3, None, Instant::now()));
                    } else {
                        // Planned after its record's batch, which is made below.
                        new_blobs.push((b.blake3, info));
                    }
                }
            }
            seq += 1;
        }
        self.flush_batch(&mut batch);
        for (hash, info) in new_blobs {
            self.add_blob(hash, info, None);
        }
        self.planned_until = self.planned_until.max(snap.len);
        Ok(())
    }

    fn flush_batch(&mut self, batch: &mut Vec<(u64, Vec<u8>)>) {
        if batch.is_empty() {
            return;
        }
        let mut body = Vec::new();
        stream::write_header(&mut body);
        let first = batch[0].0;
        let mut hashes = Vec::new();
        for (_, bytes) in batch.iter() {
            stream::write_frame(&mut body, bytes);
            hashes.push(hex::encode(record_hash(bytes)));
        }
        let id = self.new_id();
        let mut item = Item::new(id, Class::RecordHeaders, body.len() as u64).with_order_key(first);
        if let Some(prev) = self.last_record_item {
            item = item.after(prev);
        }
        self.planner.add(item).expect("fresh id");
        self.works.insert(
            id,
            Work::Records {
                first,
                hashes,
                stream: Arc::new(body),
            },
        );
        self.record_items.insert(first, id);
        self.last_record_item = Some(id);
        batch.clear();
    }

    fn add_alerts(&mut self, record: &Record, hash: &Hash, seq: u64) {
        if let Some(key) = &self.engine.options.key {
            if !self.state.flag_frames_acked.contains(&seq) {
                if let Some(frame) = flag_frame_from_record(record, hash) {
                    if let Ok(bytes) = sign_flag_frame(&frame, key) {
                        let id = self.new_id();
                        let item =
                            Item::new(id, Class::FlagFrame, bytes.len() as u64).with_order_key(seq);
                        self.planner.add(item).expect("fresh id");
                        self.works.insert(
                            id,
                            Work::Frame {
                                seq,
                                bytes: Arc::new(bytes),
                            },
                        );
                    }
                }
            }
        }
        self.unsent_flags.insert(seq, (record.clone(), *hash));
        if self.planner.profile().carries(Class::Beacon) {
            self.add_beacon(record, hash, seq);
        }
    }

    /// Queues the AIS beacon of a flag record (once).
    fn add_beacon(&mut self, record: &Record, hash: &Hash, seq: u64) {
        if !self.state.beacons_sent.contains(&seq) && self.beacons_queued.insert(seq) {
            let beacon = beacon_from_record(record, hash, BeaconAlert::Flag)
                .encode()
                .to_vec();
            let id = self.new_id();
            let item = Item::new(id, Class::Beacon, beacon.len() as u64).with_order_key(seq);
            self.planner.add(item).expect("fresh id");
            self.works.insert(
                id,
                Work::Beacon {
                    seq,
                    bytes: Arc::new(beacon),
                },
            );
        }
    }

    fn add_blob(&mut self, hash: Hash, info: BlobInfo, status: Option<&BlobStatus>) {
        let id = self.new_id();
        let mut item = Item::new(id, info.class, info.length).with_order_key(info.seq);
        if let Some(s) = status {
            for r in &s.received {
                item = item.with_acked(r[0], r[1] - r[0]);
            }
        }
        if info.seq >= self.cloud_next {
            if let Some((_, batch)) = self.record_items.range(..=info.seq).next_back() {
                item = item.after(*batch);
            }
        }
        self.planner.add(item).expect("fresh id");
        self.works.insert(
            id,
            Work::Blob {
                hash,
                length: info.length,
                path: info.path,
            },
        );
    }

    /// Drops alerts of records the cloud now holds: the record itself carries the flag.
    fn drop_moot_alerts(&mut self) {
        let keep = self.unsent_flags.split_off(&self.cloud_next);
        self.unsent_flags = keep;
        let moot: Vec<ItemId> = self
            .works
            .iter()
            .filter_map(|(id, w)| match w {
                Work::Frame { seq, .. } | Work::Beacon { seq, .. } if *seq < self.cloud_next => {
                    Some(*id)
                }
                _ => None,
            })
            .collect();
        for id in moot {
            if self.planner.is_complete(id) == Some(false) {
                self.planner.remove(id);
                self.works.remove(&id);
            }
        }
    }

    fn on_done(&mut self, done: Done, events: &mut dyn FnMut(&SyncEvent)) -> Result<(), SyncError> {
        let answered = match &done {
            Done::Sent { result, .. } => result.is_ok(),
            Done::Probed { result, .. } => result.is_ok(),
        };
        if answered && self.link_failing {
            // The link is back: what waits for a retry goes now, not after its backoff.
            self.link_failing = false;
            self.planner.end_backoffs();
        }
        match done {
            Done::Probed {
                hash,
                item: Some(id),
                result,
            } => {
                // After a failed chunk: acknowledge what the cloud kept of it. While the link
                // is still down, ask again shortly (the chunk's own retry backs off longer).
                self.probes_in_flight -= 1;
                if matches!(&result, Err(e) if transient(e))
                    && self.planner.is_complete(id) == Some(false)
                {
                    self.probes
                        .push((hash, Some(id), Instant::now() + PROBE_RETRY));
                }
                if let (Ok(status), Some(Work::Blob { length, .. })) =
                    (result, self.works.get(&id).cloned())
                {
                    let ranges: Vec<(u64, u64)> = if status.complete {
                        vec![(0, length)]
                    } else {
                        status
                            .received
                            .iter()
                            .map(|r| (r[0], r[1] - r[0]))
                            .collect()
                    };
                    let class = self.planner.item(id).map_or(Class::Bulk, |i| i.class);
                    let mut new_bytes = 0;
                    let mut complete = false;
                    for (o, l) in ranges {
                        if l > 0 {
                            if let Ok(out) = self.planner.ack(id, o, l) {
                                new_bytes += out.new_bytes;
                                complete |= out.complete;
                            }
                        }
                    }
                    let c = self.counters(class);
                    c.bytes_acked += new_bytes;
                    c.bytes_salvaged += new_bytes;
                    if complete {
                        c.items_done += 1;
                    }
                }
            }
            Done::Probed {
                hash,
                item: None,
                result,
            } => {
                self.probes_in_flight -= 1;
                let Some(info) = self.blob_waiting.remove(&hash) else {
                    return Ok(());
                };
                match result {
                    Ok(status) if status.complete => {}
                    Ok(status) => self.add_blob(hash, info, Some(&status)),
                    Err(e) if transient(&e) => {
                        self.blob_waiting.insert(hash, info);
                        self.probes.push((hash, None, Instant::now() + PROBE_RETRY));
                        self.report.failures += 1;
                    }
                    Err(e) => {
                        return Err(SyncError::Refused {
                            what: format!("the status of blob {}", hex::encode(hash)),
                            source: e,
                        })
                    }
                }
            }
            Done::Sent {
                id,
                offset,
                len,
                result,
            } => {
                self.in_flight -= 1;
                let Some(work) = self.works.get(&id).cloned() else {
                    return Ok(());
                };
                let class = self
                    .planner
                    .item(id)
                    .map(|i| i.class)
                    .unwrap_or(Class::Bulk);
                if class.is_alert() {
                    self.alerts_in_flight -= 1;
                }
                match result {
                    Ok(answer) => {
                        let mut acked = vec![(offset, len)];
                        match (&work, answer) {
                            (Work::Frame { seq, .. }, Answer::Frame(status)) => {
                                self.state.flag_frames_acked.push(*seq);
                                events(&SyncEvent::FlagFrame {
                                    sequence: *seq,
                                    status,
                                });
                            }
                            (Work::Beacon { seq, .. }, _) => self.state.beacons_sent.push(*seq),
                            (Work::Records { first, hashes, .. }, Answer::Records(outcome)) => {
                                push::check_batch_answer(*first, hashes, &outcome)
                                    .map_err(SyncError::Local)?;
                                let end = first + hashes.len() as u64;
                                self.cloud_next = self.cloud_next.max(end);
                                self.report.cloud_records = self.cloud_next;
                                self.drop_moot_alerts();
                            }
                            (Work::Blob { length, .. }, Answer::Chunk(status)) => {
                                if status.complete {
                                    acked = vec![(0, *length)];
                                } else {
                                    acked.extend(
                                        status.received.iter().map(|r| (r[0], r[1] - r[0])),
                                    );
                                }
                            }
                            _ => {}
                        }
                        let now_ms = self.elapsed_ms();
                        let mut new_bytes = 0;
                        let mut complete = false;
                        for (o, l) in acked {
                            if l == 0 {
                                continue;
                            }
                            if let Ok(out) = self.planner.ack(id, o, l) {
                                new_bytes += out.new_bytes;
                                complete |= out.complete;
                            }
                        }
                        let c = self.counters(class);
                        c.bytes_acked += new_bytes;
                        c.first_ack_ms.get_or_insert(now_ms);
                        c.last_ack_ms = Some(now_ms);
                        if complete {
                            c.items_done += 1;
                        }
                    }
                    Err(e) => {
                        self.counters(class).bytes_failed += len;
                        self.state.bytes_unacknowledged += len;
                        let what = describe(&work, offset, len);
                        if transient(&e) {
                            self.report.failures += 1;
                            self.link_failing = true;
                            if let Work::Blob { hash, .. } = &work {
                                // The cloud may have kept part of the chunk: ask before the retry.
                                self.probes.push((*hash, Some(id), Instant::now()));
                            }
                            events(&SyncEvent::Retry {
                                what,
                                error: e.to_string(),
                            });
                            let _ = self.planner.fail(id, self.engine.now().mono);
                        } else if class.is_alert() {
                            // A frame the cloud cannot take: the record will carry the flag.
                            events(&SyncEvent::Retry {
                                what: format!("{what} (dropped: the record carries the flag)"),
                                error: e.to_string(),
                            });
                            self.planner.remove(id);
                            self.works.remove(&id);
                        } else if e.code() == Some("sequence_gap") {
                            return Err(SyncError::Local(format!(
                                "the cloud's head moved under this sync ({e}); run it again"
                            )));
                        } else {
                            return Err(SyncError::Refused { what, source: e });
                        }
                    }
                }
            }
        }
        Ok(())
    }

    fn save_progress(&mut self) {
        let now = self.engine.now();
        let stats = self.planner.stats(now);
        self.state.cloud_records = self.cloud_next;
        self.state.classes = class_progress(&stats);
        self.state.updated_ms = now_ms();
        let _ = self.state.save(&self.engine.access.dir());
    }

    fn progress_line(&self, link: &str, blocked: Option<String>) -> ProgressLine {
        let now = self.engine.now();
        let stats = self.planner.stats(now);
        let acked: u64 = self.report.classes.values().map(|c| c.bytes_acked).sum();
        let secs = self.started.elapsed().as_secs_f64().max(1e-3);
        ProgressLine {
            link: link.to_owned(),
            shaped_rate_bytes_per_s: stats.rate_bytes_per_s,
            goodput_bytes_per_s: acked as f64 / secs,
            classes: class_progress(&stats),
            blocked,
        }
    }

    #[allow(clippy::too_many_arguments)]
    fn main_loop(
        &mut self,
        watcher: &mut LinkWatcher,
        profile: &mut Option<LinkProfile>,
        job_tx: &mpsc::Sender<Job>,
        done_rx: &mpsc::Receiver<Done>,
        device_cell: &Arc<Mutex<String>>,
        events: &mut dyn FnMut(&SyncEvent),
    ) -> Result<(), SyncError> {
        let opts = &self.engine.options;
        let mut last_progress = Instant::now();
        let mut last_refresh = Instant::now();
        let mut stuck_since: Option<Instant> = None;
        let mut started = false;
        let mut blocked: Option<String> = None;
        loop {
            if opts
                .stop
                .as_ref()
                .is_some_and(|s| s.load(Ordering::Relaxed))
            {
                return Ok(());
            }
            // Link changes.
            if let Some(reading) = watcher.poll() {
                let reading = reading.clone();
                events(&SyncEvent::Link(reading.clone()));
                self.state.link = reading.describe();
                *profile = self.engine.profile_for(&reading)?;
                if let Some(p) = profile {
                    self.report.link_changes += 1;
                    self.report.links.push(p.name.clone());
                    self.planner.set_profile(p.clone());
                    if p.carries(Class::Beacon) {
                        let flags: Vec<_> = self
                            .unsent_flags
                            .iter()
                            .map(|(s, (r, h))| (*s, r.clone(), *h))
                            .collect();
                        for (seq, record, hash) in flags {
                            self.add_beacon(&record, &hash, seq);
                        }
                    }
                }
            }
            let Some(link) = profile.clone() else {
                // Link down.
                let since = *stuck_since.get_or_insert_with(Instant::now);
                if !opts.watch && since.elapsed() > opts.give_up_after {
                    return Err(SyncError::GaveUp(format!(
                        "the link is {}",
                        watcher.current().describe()
                    )));
                }
                self.wait(done_rx, opts.link_poll, events)?;
                continue;
            };
            if !started {
                self.refresh(true, events)?;
                *device_cell.lock().expect("device") = self.device.clone();
                started = true;
                last_refresh = Instant::now();
            } else if opts.watch && last_refresh.elapsed() >= opts.refresh {
                self.refresh(false, events)?;
                last_refresh = Instant::now();
            }
            let workers = requests_in_flight(&link, opts.workers);
            // Probes go first (they are small and decide what is sent).
            while self.in_flight + self.probes_in_flight < workers - 1 {
                let now = Instant::now();
                let Some(i) = self.probes.iter().position(|p| p.2 <= now) else {
                    break;
                };
                let (hash, item, _) = self.probes.swap_remove(i);
                self.probes_in_flight += 1;
                job_tx
                    .send(Job::Probe { hash, item })
                    .map_err(|_| SyncError::Local("uplink workers stopped".into()))?;
            }
            if last_progress.elapsed() >= opts.progress_every {
                events(&SyncEvent::Progress(
                    self.progress_line(&link.name, blocked.clone()),
                ));
                self.save_progress();
                last_progress = Instant::now();
            }
            // Decide.
            let busy = self.in_flight + self.probes_in_flight;
            let alert_pending = self
                .planner
                .stats(self.engine.now())
                .classes
                .iter()
                .any(|c| c.class.is_alert() && c.carried && c.pending_bytes > c.in_flight_bytes);
            let free = workers.saturating_sub(busy);
            if free == 0 || (free == 1 && !alert_pending && busy > 0) {
                self.wait(done_rx, Duration::from_millis(200), events)?;
                continue;
            }
            let now = self.engine.now();
            match self.planner.next(now) {
                Decision::Send {
                    id,
                    class,
                    offset,
                    len,
                } => {
                    stuck_since = None;
                    blocked = None;
                    let work = self
                        .works
                        .get(&id)
                        .cloned()
                        .expect("work of a planned item");
                    self.in_flight += 1;
                    if class.is_alert() {
                        self.alerts_in_flight += 1;
                    }
                    let today = utc_day(now.wall.0);
                    self.state.count_sent(&link.name, &today, len);
                    self.counters(class).bytes_sent += len;
                    job_tx
                        .send(Job::Send {
                            id,
                            work,
                            offset,
                            len,
                        })
                        .map_err(|_| SyncError::Local("uplink workers stopped".into()))?;
                }
                Decision::Wait(d) => {
                    self.wait(done_rx, d.min(Duration::from_millis(200)), events)?;
                }
                Decision::Idle => {
                    if busy > 0 || !self.probes.is_empty() || !self.blob_waiting.is_empty() {
                        self.wait(done_rx, Duration::from_millis(200), events)?;
                        continue;
                    }
                    blocked = None;
                    if self.cloud_next >= self.ledger_len
                        && self.snapshot_len_at_receipt != Some(self.ledger_len)
                        && self.ledger_len > 0
                    {
                        if self.receipt_size >= self.ledger_len {
                            self.snapshot_len_at_receipt = Some(self.ledger_len);
                        } else {
                            let device = self.device.clone();
                            let r = self.engine.access.with(|l| {
                                Ok(push::obtain_receipt(
                                    l,
                                    &self.engine.client,
                                    &device,
                                    &self.engine.options.trusted_cloud_keys,
                                )?)
                            });
                            match r {
                                Ok(r) => {
                                    self.receipt_size = r.size;
                                    self.state.receipt_size = r.size;
                                    self.snapshot_len_at_receipt = Some(self.ledger_len);
                                    events(&SyncEvent::Receipt(r.clone()));
                                    self.report.receipt = Some(r);
                                }
                                Err(SyncError::Push(PushError::Client { source, .. }))
                                    if transient(&source) =>
                                {
                                    self.report.failures += 1;
                                    events(&SyncEvent::Retry {
                                        what: "the checkpoint".into(),
                                        error: source.to_string(),
                                    });
                                    self.wait(done_rx, Duration::from_millis(500), events)?;
                                    continue;
                                }
                                Err(e) => return Err(e),
                            }
                        }
                    }
                    self.report.complete = self.receipt_size >= self.ledger_len;
                    self.report.held = None;
                    if !opts.watch {
                        events(&SyncEvent::Progress(self.progress_line(&link.name, None)));
                        return Ok(());
                    }
                    self.wait(
                        done_rx,
                        opts.refresh.min(Duration::from_millis(200)),
                        events,
                    )?;
                }
                Decision::Blocked { reason } => {
                    let text = reason.to_string();
                    blocked = Some(text.clone());
                    if busy > 0 {
                        self.wait(done_rx, Duration::from_millis(200), events)?;
                        continue;
                    }
                    use super::planner::BlockReason as B;
                    let only_held = matches!(
                        reason,
                        B::ClassNotCarried { .. } | B::BudgetExhausted { .. } | B::TooLarge { .. }
                    );
                    if !opts.watch && only_held && self.probes.is_empty() {
                        // Everything this link may carry is done.
                        self.report.complete = false;
                        self.report.held = Some(text);
                        events(&SyncEvent::Progress(
                            self.progress_line(&link.name, blocked.clone()),
                        ));
                        return Ok(());
                    }
                    let since = *stuck_since.get_or_insert_with(Instant::now);
                    if !opts.watch && since.elapsed() > opts.give_up_after {
                        return Err(SyncError::GaveUp(text));
                    }
                    self.wait(done_rx, Duration::from_millis(200), events)?;
                }
            }
        }
    }

    /// Waits up to `d` for a completion and handles it (and any others already there).
    fn wait(
        &mut self,
        done_rx: &mpsc::Receiver<Done>,
        d: Duration,
        events: &mut dyn FnMut(&SyncEvent),
    ) -> Result<(), SyncError> {
        if self.in_flight + self.probes_in_flight == 0 {
            std::thread::sleep(d);
            return Ok(());
        }
        match done_rx.recv_timeout(d) {
            Ok(done) => self.on_done(done, events)?,
            Err(mpsc::RecvTimeoutError::Timeout) => return Ok(()),
            Err(mpsc::RecvTimeoutError::Disconnected) => {
                return Err(SyncError::Local("uplink workers stopped".into()))
            }
        }
        while let Ok(done) = done_rx.try_recv() {
            self.on_done(done, events)?;
        }
        Ok(())
    }
}

/// Per class progress from the planner's statistics, by class name.
fn class_progress(stats: &super::planner::Stats) -> BTreeMap<String, ClassProgress> {
    stats
        .classes
        .iter()
        .map(|c| {
            (
                c.class.as_str().to_owned(),
                ClassProgress {
                    pending_bytes: c.pending_bytes,
                    acked_bytes: c.acked_bytes,
                    pending_items: c.items as u64,
                    eta_s: c.eta_ms.map(|ms| ms as f64 / 1000.0),
                    carried: c.carried,
                },
            )
        })
        .collect()
}

/// Pause before a blob status request that failed is sent again.
const PROBE_RETRY: Duration = Duration::from_millis(200);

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

fn describe(work: &Work, offset: u64, len: u64) -> String {
    match work {
        Work::Frame { seq, .. } => format!("the flag frame of record {seq}"),
        Work::Beacon { seq, .. } => format!("the beacon of record {seq}"),
        Work::Records { first, hashes, .. } => {
            format!("records {first}..{}", first + hashes.len() as u64)
        }
        Work::Blob { hash, .. } => format!(
            "bytes {offset}..{} of blob {}",
            offset + len,
            hex::encode(hash)
        ),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ledger::Entry;
    use eds_proto::record::DeviceId;

    /// The frames the alert classes carry fit the links that carry them: the largest signed
    /// flag frame a ledger can produce (64-byte device id, 32-byte class, WGS84 location) fits
    /// one message of every profile carrying flag frames, and a beacon one AIS message.
    #[test]
    fn alert_frames_fit_their_links() {
        let dir = tempfile::tempdir().unwrap();
        let key = SigningKey::from_bytes(&[9; 32]);
        let ledger = Ledger::open(dir.path()).unwrap();
        let device = DeviceId::new("d".repeat(64)).unwrap();
        let payload = serde_json::json!({
            "deviation_mm": -1234.5,
            "class": "c".repeat(32),
            "location": {"lat": -33.8568, "lon": 151.2153, "alt_m": 12.5},
        });
        let a = ledger
            .append(
                &key,
                Entry::new(RecordKind::Flag, device).with_payload(payload.to_string().into_bytes()),
            )
            .unwrap();
        let bytes = ledger.get(a.sequence).unwrap().unwrap();
        let record = decode(&bytes, a.sequence).unwrap();
        let frame = flag_frame_from_record(&record, &a.hash).unwrap();
        let signed = sign_flag_frame(&frame, &key).unwrap();
        assert_eq!(signed.len(), eds_proto::frames::MAX_FLAG_FRAME_BYTES);
        let beacon = beacon_from_record(&record, &a.hash, BeaconAlert::Flag).encode();
        let profiles = Profiles::builtin();
        let mut checked = 0;
        for p in profiles.iter() {
            if p.carries(Class::FlagFrame) {
                assert!(signed.len() <= p.max_message_bytes, "{}", p.name);
                checked += 1;
            }
            if p.carries(Class::Beacon) {
                assert!(beacon.len() <= p.max_message_bytes, "{}", p.name);
            }
        }
        assert!(checked >= 5);
        let ais = profiles.get("ais").unwrap();
        assert!(ais.carries(Class::Beacon) && !ais.carries(Class::FlagFrame));
        assert!(beacon.len() <= ais.max_message_bytes);
        let vdes = profiles.get("vdes-ter").unwrap();
        assert!(signed.len() <= vdes.max_message_bytes);
    }
}
