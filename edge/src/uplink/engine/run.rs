//! The state of one run and its main loop: link changes (out of coverage is a state, not an
//! error), the first contact with the cloud, ledger refreshes, probes, planner decisions, the
//! receipt when caught up.

use std::collections::{BTreeMap, HashMap, HashSet};
use std::sync::atomic::Ordering;
use std::sync::mpsc;
use std::time::{Duration, Instant};

use eds_proto::record::{Hash, Record};

use super::super::link_state::{LinkReading, LinkSource, LinkWatcher};
use super::super::planner::{BlockReason, Class, Decision, ItemId, Planner};
use super::super::profile::LinkProfile;
use super::super::status::{now_ms, utc_day, SyncState};
use super::items::BlobInfo;
use super::report::{class_progress, ClassCounters, ProgressLine, SyncEvent, SyncReport};
use super::work::{transient, Done, Job, Work};
use super::{requests_in_flight, Engine, SyncError};
use crate::push::{self, PushError};

/// The state of one run.
pub(super) struct Run<'a> {
    pub(super) engine: &'a Engine,
    pub(super) planner: Planner,
    pub(super) state: &'a mut SyncState,
    pub(super) report: &'a mut SyncReport,
    pub(super) started: Instant,
    pub(super) works: HashMap<ItemId, Work>,
    pub(super) next_id: ItemId,
    /// The link profile in use; `None` while the link is down (or unknown).
    pub(super) profile: Option<LinkProfile>,
    /// Whether the cloud's head is known and the ledger planned (the first contact).
    pub(super) contacted: bool,
    /// When the first contact is tried again (the cloud did not answer).
    pub(super) contact_at: Instant,
    pub(super) contact_backoff: Duration,
    /// Since when nothing could move (link down, cloud unreachable, blocked), for
    /// `give_up_after` without `watch`.
    pub(super) stuck_since: Option<Instant>,
    /// Records the cloud holds (as far as known).
    pub(super) cloud_next: u64,
    pub(super) ledger_len: u64,
    pub(super) device: String,
    /// Record batch items by first sequence.
    pub(super) record_items: BTreeMap<u64, ItemId>,
    /// Record batch items with a request in flight.
    pub(super) records_in_flight: HashSet<ItemId>,
    /// Record batches that failed and wait (parked) for the cloud's head.
    pub(super) parked_batches: Vec<ItemId>,
    /// Records up to here are planned (or stored).
    pub(super) planned_until: u64,
    pub(super) blobs_known: HashSet<Hash>,
    /// Blobs whose status is being probed before they are planned.
    pub(super) blob_waiting: HashMap<Hash, BlobInfo>,
    /// Blob status requests to send: `(hash, item, not before)`.
    pub(super) probes: Vec<(Hash, Option<ItemId>, Instant)>,
    pub(super) probes_in_flight: usize,
    /// A head request is wanted at this time.
    pub(super) head_probe_due: Option<Instant>,
    pub(super) head_probe_in_flight: bool,
    pub(super) in_flight: usize,
    pub(super) alerts_in_flight: usize,
    pub(super) receipt_size: u64,
    pub(super) snapshot_len_at_receipt: Option<u64>,
    /// Flag records the cloud does not hold yet (for beacons when an AIS link comes up).
    pub(super) unsent_flags: BTreeMap<u64, (Record, Hash)>,
    pub(super) beacons_queued: HashSet<u64>,
    /// Set by a transient failure, cleared by the next answer.
    pub(super) link_failing: bool,
    /// The ledger changed since the last refresh (a filesystem notification).
    pub(super) refresh_due: bool,
    pub(super) last_refresh: Instant,
    /// `state.waiting` as last saved.
    pub(super) saved_waiting: Option<String>,
}

/// What the loop does after a decision.
enum Flow {
    Continue,
    Done,
}

/// Shortest pause between two ledger refreshes prompted by notifications (a burst of appends
/// is read in one go).
const MIN_REFRESH: Duration = Duration::from_millis(20);

/// Longest pause between two tries of the first contact while the cloud does not answer.
const MAX_CONTACT_BACKOFF: Duration = Duration::from_secs(2);

/// Longest wait of the loop when nothing happens (completions and notifications end it early).
const TICK: Duration = Duration::from_millis(200);

impl<'a> Run<'a> {
    pub(super) fn new(
        engine: &'a Engine,
        planner: Planner,
        profile: Option<LinkProfile>,
        state: &'a mut SyncState,
        report: &'a mut SyncReport,
        started: Instant,
    ) -> Self {
        Run {
            engine,
            planner,
            state,
            report,
            started,
            works: HashMap::new(),
            next_id: 1,
            profile,
            contacted: false,
            contact_at: started,
            contact_backoff: Duration::from_millis(100),
            stuck_since: None,
            cloud_next: 0,
            ledger_len: 0,
            device: String::new(),
            record_items: BTreeMap::new(),
            records_in_flight: HashSet::new(),
            parked_batches: Vec::new(),
            planned_until: 0,
            blobs_known: HashSet::new(),
            blob_waiting: HashMap::new(),
            probes: Vec::new(),
            probes_in_flight: 0,
            head_probe_due: None,
            head_probe_in_flight: false,
            in_flight: 0,
            alerts_in_flight: 0,
            receipt_size: 0,
            snapshot_len_at_receipt: None,
            unsent_flags: BTreeMap::new(),
            beacons_queued: HashSet::new(),
            link_failing: false,
            refresh_due: false,
            last_refresh: started,
            saved_waiting: None,
        }
    }
}

impl Run<'_> {
    pub(super) fn elapsed_ms(&self) -> u64 {
        self.started.elapsed().as_millis() as u64
    }

    pub(super) fn counters(&mut self, class: Class) -> &mut ClassCounters {
        self.report
            .classes
            .entry(class.as_str().to_owned())
            .or_default()
    }

    pub(super) fn new_id(&mut self) -> ItemId {
        let id = self.next_id;
        self.next_id += 1;
        id
    }

    /// Requests on the workers now.
    pub(super) fn busy(&self) -> usize {
        self.in_flight + self.probes_in_flight + usize::from(self.head_probe_in_flight)
    }

    pub(super) fn save_progress(&mut self) {
        let now = self.engine.now();
        let stats = self.planner.stats(now);
        self.state.cloud_records = self.cloud_next;
        self.state.classes = class_progress(&stats);
        self.state.updated_ms = now_ms();
        let _ = self.state.save(&self.engine.access.dir());
    }

    pub(super) fn progress_line(&self, link: &str, blocked: Option<String>) -> ProgressLine {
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

    /// Records why nothing moves (shown by `eds sync status`), saving the state file when that
    /// changes.
    fn set_waiting(&mut self, why: Option<String>) {
        if self.state.waiting != why {
            self.state.waiting = why;
            self.save_progress();
        }
    }

    /// Saves the state file if the reason for waiting is not on disk yet.
    fn save_waiting(&mut self) {
        if self.state.waiting != self.saved_waiting {
            self.saved_waiting = self.state.waiting.clone();
            self.save_progress();
        }
    }

    /// Without `watch`: gives up once nothing could move for `give_up_after`.
    fn check_stuck(&mut self, why: impl FnOnce() -> String) -> Result<(), SyncError> {
        let since = *self.stuck_since.get_or_insert_with(Instant::now);
        let opts = &self.engine.options;
        if !opts.watch && since.elapsed() > opts.give_up_after {
            return Err(SyncError::GaveUp(why()));
        }
        Ok(())
    }

    /// Follows the link source: a new reading switches the planner to its profile. A name that
    /// is no known profile reads as the link being down (a router's file may name a link this
    /// build does not know), except when it was given as a fixed link (a configuration error).
    fn follow_link(
        &mut self,
        watcher: &mut LinkWatcher,
        events: &mut dyn FnMut(&SyncEvent),
    ) -> Result<(), SyncError> {
        let Some(reading) = watcher.poll() else {
            return Ok(());
        };
        let mut reading = reading.clone();
        let profile = match self.engine.profile_for(&reading) {
            Ok(p) => p,
            Err(problem) if matches!(self.engine.options.link, LinkSource::Fixed(_)) => {
                return Err(SyncError::Local(problem))
            }
            Err(problem) => {
                reading = LinkReading::down(problem);
                None
            }
        };
        events(&SyncEvent::Link(reading.clone()));
        self.state.link = reading.describe();
        self.profile = profile;
        let Some(p) = &self.profile else {
            return Ok(());
        };
        self.report.link_changes += 1;
        self.report.links.push(p.name.clone());
        self.planner.set_profile(p.clone());
        // A new chance: try the first contact at once.
        self.contact_at = Instant::now();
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
        Ok(())
    }

    /// The first contact with the cloud (its head, then the plan). `false` while the cloud
    /// does not answer: tried again with a short backoff, and at once when the link changes.
    fn contact(&mut self, events: &mut dyn FnMut(&SyncEvent)) -> Result<bool, SyncError> {
        if Instant::now() < self.contact_at {
            return Ok(false);
        }
        if self.start(events)? {
            self.contacted = true;
            self.last_refresh = Instant::now();
            return Ok(true);
        }
        self.contact_at = Instant::now() + self.contact_backoff;
        self.contact_backoff = (self.contact_backoff * 2).min(MAX_CONTACT_BACKOFF);
        Ok(false)
    }

    /// Sends the blob status and head requests that are due (they are small and decide what
    /// is sent), keeping one worker free for alerts.
    fn dispatch_probes(
        &mut self,
        workers: usize,
        job_tx: &mpsc::Sender<Job>,
    ) -> Result<(), SyncError> {
        let send = |job| {
            job_tx
                .send(job)
                .map_err(|_| SyncError::Local("uplink workers stopped".into()))
        };
        if self.link_failing && !self.head_probe_in_flight && self.head_probe_due.is_none() {
            // Find out when the link is back, rather than wait out a retry backoff.
            self.want_head(super::answers::HEAD_PROBE_EVERY);
        }
        let now = Instant::now();
        if self.head_probe_due.is_some_and(|d| d <= now)
            && !self.head_probe_in_flight
            && self.busy() < workers - 1
        {
            self.head_probe_due = None;
            self.head_probe_in_flight = true;
            send(Job::Head)?;
        }
        while self.busy() < workers - 1 {
            let Some(i) = self.probes.iter().position(|p| p.2 <= now) else {
                break;
            };
            let (hash, item, _) = self.probes.swap_remove(i);
            self.probes_in_flight += 1;
            send(Job::Probe { hash, item })?;
        }
        Ok(())
    }

    pub(super) fn main_loop(
        &mut self,
        watcher: &mut LinkWatcher,
        job_tx: &mpsc::Sender<Job>,
        done_rx: &mpsc::Receiver<Done>,
        set_device: &dyn Fn(&str),
        events: &mut dyn FnMut(&SyncEvent),
    ) -> Result<(), SyncError> {
        let engine = self.engine;
        let opts = &engine.options;
        let mut last_progress = Instant::now();
        let mut blocked: Option<String> = None;
        loop {
            if opts
                .stop
                .as_ref()
                .is_some_and(|s| s.load(Ordering::Relaxed))
            {
                return Ok(());
            }
            self.follow_link(watcher, events)?;
            let Some(link) = self.profile.clone() else {
                let reading = watcher.current().describe();
                self.set_waiting(Some(format!("the link is {reading}")));
                self.check_stuck(|| format!("the link is {reading}"))?;
                self.wait(done_rx, opts.link_poll, events)?;
                continue;
            };
            // A pass-based link (S-VDES) is down between its passes.
            let pass = link.pass_at(engine.now().wall.0);
            if !pass.is_open() {
                let opens_in = pass.next_change().unwrap_or(opts.link_poll);
                let why = format!(
                    "{} is between passes: the next opens in {} s",
                    link.name,
                    opens_in.as_secs()
                );
                self.set_waiting(Some(why.clone()));
                self.check_stuck(|| why)?;
                self.wait(done_rx, opens_in.min(opts.link_poll), events)?;
                continue;
            }
            if !self.contacted {
                if !self.contact(events)? {
                    self.save_waiting();
                    let why = self.state.waiting.clone().unwrap_or_default();
                    self.check_stuck(|| why)?;
                    let until = self.contact_at.saturating_duration_since(Instant::now());
                    self.wait(done_rx, until.min(opts.link_poll), events)?;
                    continue;
                }
                set_device(&self.device);
            } else if opts.watch {
                let since = self.last_refresh.elapsed();
                if (self.refresh_due && since >= MIN_REFRESH) || since >= opts.refresh {
                    self.refresh_due = false;
                    self.refresh()?;
                    self.last_refresh = Instant::now();
                }
            }
            let workers = requests_in_flight(&link, opts.workers);
            self.dispatch_probes(workers, job_tx)?;
            if last_progress.elapsed() >= opts.progress_every {
                events(&SyncEvent::Progress(
                    self.progress_line(&link.name, blocked.clone()),
                ));
                self.save_progress();
                last_progress = Instant::now();
            }
            match self.decide(&link, workers, job_tx, done_rx, &mut blocked, events)? {
                Flow::Continue => {}
                Flow::Done => return Ok(()),
            }
        }
    }

    /// Asks the planner what to send and acts on its decision.
    fn decide(
        &mut self,
        link: &LinkProfile,
        workers: usize,
        job_tx: &mpsc::Sender<Job>,
        done_rx: &mpsc::Receiver<Done>,
        blocked: &mut Option<String>,
        events: &mut dyn FnMut(&SyncEvent),
    ) -> Result<Flow, SyncError> {
        let busy = self.busy();
        let alert_pending = self
            .planner
            .stats(self.engine.now())
            .classes
            .iter()
            .any(|c| c.class.is_alert() && c.carried && c.pending_bytes > c.in_flight_bytes);
        let free = workers.saturating_sub(busy);
        if free == 0 || (free == 1 && !alert_pending && busy > 0) {
            self.wait(done_rx, TICK, events)?;
            return Ok(Flow::Continue);
        }
        let now = self.engine.now();
        match self.planner.next(now) {
            Decision::Send {
                id,
                class,
                offset,
                len,
            } => {
                self.stuck_since = None;
                self.state.waiting = None;
                *blocked = None;
                let work = self
                    .works
                    .get(&id)
                    .cloned()
                    .expect("work of a planned item");
                self.in_flight += 1;
                if class.is_alert() {
                    self.alerts_in_flight += 1;
                }
                if matches!(work, Work::Records { .. }) {
                    self.records_in_flight.insert(id);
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
                        compact: self.engine.options.acks.compact_on(link),
                    })
                    .map_err(|_| SyncError::Local("uplink workers stopped".into()))?;
            }
            Decision::Wait(d) => self.wait(done_rx, d.min(TICK), events)?,
            Decision::Idle => return self.on_idle(link, done_rx, blocked, events),
            Decision::Blocked { reason } => {
                return self.on_blocked(link, reason, done_rx, blocked, events)
            }
        }
        Ok(Flow::Continue)
    }

    /// Nothing left to send: take a receipt once the cloud holds the whole ledger; without
    /// `watch`, the sync is done.
    fn on_idle(
        &mut self,
        link: &LinkProfile,
        done_rx: &mpsc::Receiver<Done>,
        blocked: &mut Option<String>,
        events: &mut dyn FnMut(&SyncEvent),
    ) -> Result<Flow, SyncError> {
        if self.busy() > 0
            || !self.probes.is_empty()
            || !self.blob_waiting.is_empty()
            || self.head_probe_due.is_some()
        {
            self.wait(done_rx, TICK, events)?;
            return Ok(Flow::Continue);
        }
        *blocked = None;
        if self.cloud_next >= self.ledger_len
            && self.snapshot_len_at_receipt != Some(self.ledger_len)
            && self.ledger_len > 0
        {
            if self.receipt_size >= self.ledger_len {
                self.snapshot_len_at_receipt = Some(self.ledger_len);
            } else {
                let device = self.device.clone();
                let held = self.ledger_len;
                let r = self.engine.access.with(|l| {
                    Ok(push::obtain_receipt_within(
                        l,
                        &self.engine.client,
                        &device,
                        &self.engine.options.trusted_cloud_keys,
                        held,
                    )?)
                });
                match r {
                    // Records were appended since the snapshot (a recorder beside the uplink):
                    // send them, then take the receipt.
                    Ok(None) => {
                        self.refresh_due = true;
                        self.wait(done_rx, Duration::from_millis(50), events)?;
                        return Ok(Flow::Continue);
                    }
                    Ok(Some(r)) => {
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
                        self.link_failing = true;
                        events(&SyncEvent::Retry {
                            what: "the checkpoint".into(),
                            error: source.to_string(),
                        });
                        self.check_stuck(|| format!("the checkpoint did not go: {source}"))?;
                        self.wait(done_rx, Duration::from_millis(500), events)?;
                        return Ok(Flow::Continue);
                    }
                    Err(e) => return Err(e),
                }
            }
        }
        self.report.complete = self.receipt_size >= self.ledger_len;
        self.report.held = None;
        if !self.engine.options.watch {
            events(&SyncEvent::Progress(self.progress_line(&link.name, None)));
            return Ok(Flow::Done);
        }
        self.wait(done_rx, self.engine.options.refresh.min(TICK), events)?;
        Ok(Flow::Continue)
    }

    /// The planner holds everything back: wait, or (without `watch`) end when only what this
    /// link does not carry is left.
    fn on_blocked(
        &mut self,
        link: &LinkProfile,
        reason: BlockReason,
        done_rx: &mpsc::Receiver<Done>,
        blocked: &mut Option<String>,
        events: &mut dyn FnMut(&SyncEvent),
    ) -> Result<Flow, SyncError> {
        let text = reason.to_string();
        *blocked = Some(text.clone());
        if self.busy() > 0 {
            self.wait(done_rx, TICK, events)?;
            return Ok(Flow::Continue);
        }
        use BlockReason as B;
        let only_held = matches!(
            reason,
            B::ClassNotCarried { .. } | B::BudgetExhausted { .. } | B::TooLarge { .. }
        );
        if !self.engine.options.watch
            && only_held
            && self.probes.is_empty()
            && self.head_probe_due.is_none()
        {
            // Everything this link may carry is done.
            self.report.complete = false;
            self.report.held = Some(text);
            events(&SyncEvent::Progress(
                self.progress_line(&link.name, blocked.clone()),
            ));
            return Ok(Flow::Done);
        }
        self.check_stuck(|| text)?;
        self.wait(done_rx, TICK, events)?;
        Ok(Flow::Continue)
    }

    /// Waits up to `d` for a completion (or a ledger notification) and handles it, and any
    /// others already there.
    pub(super) fn wait(
        &mut self,
        done_rx: &mpsc::Receiver<Done>,
        d: Duration,
        events: &mut dyn FnMut(&SyncEvent),
    ) -> Result<(), SyncError> {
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
