//! A link simulator for tests and benchmarks: a loopback TCP proxy that shapes rate and latency
//! and cuts connections on a schedule, standing in for the slow, intermittent radio links of
//! the uplink (DESIGN §5: VDES, satellite, a dock's Ethernet).
//!
//! [`LinkSim::start`] listens on `127.0.0.1:0` and forwards every accepted connection to one
//! upstream address. Each direction (uplink: client → upstream, downlink: upstream → client)
//! is one shared channel, like one radio channel: a segment of at most [`SEGMENT`] bytes
//! occupies the channel for `len / rate` seconds, in the order the segments asked for it,
//! whichever connection they belong to. Latency is added after that, through a timestamped
//! queue per connection and direction, so it delays bytes without reducing throughput.
//!
//! While the link is down (a [`Schedule`] window, [`LinkSim::cut_now`] or
//! [`LinkSim::set_link_up`]`(false)`), every open connection is closed abruptly on both sides
//! (`SO_LINGER` 0: the peers see a reset) and the bytes it still had queued or in flight are
//! counted as lost; new connections are reset at once ([`DownMode::Refuse`]) or held without a
//! byte forwarded ([`DownMode::Blackhole`]). Everything can be changed while traffic flows, e.g.
//! to simulate docking: from VDES-like shaping with cuts to Ethernet speed.
//!
//! [`LinkSim::stats`] counts bytes per direction (read, forwarded, lost), connections, cuts, the
//! time the link was up and the bytes the shaped link could have carried in that time, so a
//! benchmark can report goodput as a ratio of the link's capacity in the same run.

use std::collections::{HashMap, VecDeque};
use std::io::{self, ErrorKind, Read, Write};
use std::net::{Shutdown, SocketAddr, TcpListener, TcpStream, ToSocketAddrs};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::thread::{self, JoinHandle};
use std::time::{Duration, Instant};

use serde::Serialize;
use socket2::SockRef;

/// Largest segment forwarded at once on a shaped direction (an unshaped one uses 16 KiB).
pub const SEGMENT: usize = 1024;

/// Segment size of an unshaped direction.
const FAST_SEGMENT: usize = 16 * 1024;

/// Credit a shaped channel may carry over, so that a late wake-up of a sleeping thread does not
/// lose capacity; also the largest burst after an idle period.
const SLACK: Duration = Duration::from_millis(50);

/// How often blocked socket calls and waits look at the stop and cut flags.
const POLL: Duration = Duration::from_millis(50);

/// Rate assumed for sizing queues when a direction is unshaped (bytes/s).
const FAST_RATE: f64 = 100e6;

/// Time to connect to the upstream.
const CONNECT_TIMEOUT: Duration = Duration::from_secs(5);

/// When the link goes down on its own.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub enum Schedule {
    /// Never: the link is up unless cut by hand.
    #[default]
    Always,
    /// Up for `up`, then down for `down`, over and over from the start.
    Periodic {
        /// Time up before each cut.
        up: Duration,
        /// Length of each cut.
        down: Duration,
    },
    /// Explicit cut windows `(start, length)`, `start` counted from the start of the schedule;
    /// in any order, overlapping windows merge.
    Windows(Vec<(Duration, Duration)>),
    /// Seeded random cuts: up periods drawn uniformly from `[up / 2, 3 up / 2]`, cuts from
    /// `[down / 2, 3 down / 2]`; the same seed gives the same windows.
    Random {
        /// Seed of the generator.
        seed: u64,
        /// Mean time up between cuts.
        up: Duration,
        /// Mean length of a cut.
        down: Duration,
    },
}

impl Schedule {
    /// The cut windows as `(start, end)` offsets from the start of the schedule, in order.
    pub fn windows(&self) -> Box<dyn Iterator<Item = (Duration, Duration)> + Send> {
        match self.clone() {
            Schedule::Always => Box::new(std::iter::empty()),
            Schedule::Periodic { up, down } => {
                if down.is_zero() {
                    return Box::new(std::iter::empty());
                }
                let period = up + down;
                Box::new((0u32..).map(move |k| {
                    let start = period * k + up;
                    (start, start + down)
                }))
            }
            Schedule::Windows(mut list) => {
                list.sort();
                let mut merged: Vec<(Duration, Duration)> = Vec::new();
                for (start, len) in list {
                    let end = start + len;
                    match merged.last_mut() {
                        Some(last) if start <= last.1 => last.1 = last.1.max(end),
                        _ if len.is_zero() => {}
                        _ => merged.push((start, end)),
                    }
                }
                Box::new(merged.into_iter())
            }
            Schedule::Random { seed, up, down } => {
                let mut rng = SplitMix(seed);
                let mut t = Duration::ZERO;
                Box::new(std::iter::from_fn(move || {
                    t += rng.around(up);
                    let start = t;
                    t += rng.around(down);
                    Some((start, t))
                }))
            }
        }
    }
}

/// SplitMix64, enough for reproducible cut schedules and test randomness.
#[derive(Debug, Clone)]
pub struct SplitMix(pub u64);

impl SplitMix {
    /// The next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }

    /// Below `n` (n > 0; the modulo bias is irrelevant for tests).
    pub fn below(&mut self, n: u64) -> u64 {
        self.next_u64() % n
    }

    /// Uniform in `[mean / 2, 3 mean / 2]`.
    fn around(&mut self, mean: Duration) -> Duration {
        let unit = (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64;
        mean.mul_f64(0.5 + unit)
    }
}

/// What happens to a connection opened while the link is down.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum DownMode {
    /// Accepted by the kernel and reset at once: the client sees a reset (or an EOF) on its
    /// first read or write.
    #[default]
    Refuse,
    /// Accepted and never forwarded, like a dead radio: the client's bytes go nowhere and no
    /// answer comes. Such a connection is reset when the link comes back up.
    Blackhole,
}

/// How a [`LinkSim`] starts out; everything but `when_down` can be changed while it runs.
#[derive(Debug, Clone, Default)]
pub struct LinkConfig {
    /// Uplink rate (client → upstream) in bytes/s; `None`: unshaped.
    pub uplink_rate: Option<u64>,
    /// Downlink rate (upstream → client) in bytes/s; `None`: unshaped.
    pub downlink_rate: Option<u64>,
    /// One-way latency added to every segment in both directions.
    pub latency: Duration,
    /// When the link goes down on its own.
    pub schedule: Schedule,
    /// What happens to connections opened while the link is down.
    pub when_down: DownMode,
}

impl LinkConfig {
    /// Both directions shaped to `bytes_per_s`, no latency, no cuts.
    pub fn shaped(bytes_per_s: u64) -> LinkConfig {
        LinkConfig {
            uplink_rate: Some(bytes_per_s),
            downlink_rate: Some(bytes_per_s),
            ..LinkConfig::default()
        }
    }
}

/// Byte counters of one direction.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct DirStats {
    /// Bytes read from the sending side.
    pub read: u64,
    /// Bytes written to the receiving side.
    pub forwarded: u64,
    /// Bytes read but never written: queued or in flight when a cut (or a failing peer) closed
    /// their connection. Once no connection is open, `read == forwarded + lost`.
    pub lost: u64,
    /// Bytes the direction could have carried while the link was up, at its shaped rate(s);
    /// `None` when it was unshaped for part of that time.
    pub capacity: Option<u64>,
}

impl DirStats {
    /// Bytes read and neither forwarded nor lost yet (queued in the simulator).
    pub fn in_flight(&self) -> u64 {
        self.read.saturating_sub(self.forwarded + self.lost)
    }
}

/// A snapshot of a [`LinkSim`]'s counters.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LinkStats {
    /// Seconds since the simulator started.
    pub elapsed_s: f64,
    /// Seconds the link was up.
    pub up_s: f64,
    /// `up_s / elapsed_s`.
    pub uptime_fraction: f64,
    /// Whether the link is up now.
    pub link_up: bool,
    /// Connections accepted and forwarded.
    pub connections: u64,
    /// Connections reset because the link was down ([`DownMode::Refuse`]).
    pub refused: u64,
    /// Connections held because the link was down ([`DownMode::Blackhole`]).
    pub held: u64,
    /// Connections reset because the upstream could not be reached.
    pub upstream_errors: u64,
    /// Forwarded connections still open (including ones being torn down).
    pub open: u64,
    /// Times the link went down.
    pub cuts: u64,
    /// Client → upstream.
    pub uplink: DirStats,
    /// Upstream → client.
    pub downlink: DirStats,
    /// Current uplink rate (bytes/s), `None`: unshaped.
    pub uplink_rate: Option<u64>,
    /// Current downlink rate (bytes/s), `None`: unshaped.
    pub downlink_rate: Option<u64>,
    /// Current one-way latency in milliseconds.
    pub latency_ms: f64,
}

impl LinkStats {
    /// `bytes` divided by the uplink's capacity while up (`None` when unshaped or zero).
    pub fn uplink_goodput(&self, bytes: u64) -> Option<f64> {
        self.uplink
            .capacity
            .filter(|&c| c > 0)
            .map(|c| bytes as f64 / c as f64)
    }
}

/// The loopback proxy; its threads stop, and its connections are reset, when it is dropped.
#[derive(Debug)]
pub struct LinkSim {
    shared: Arc<Shared>,
    addr: SocketAddr,
    threads: Vec<JoinHandle<()>>,
}

impl LinkSim {
    /// Listens on `127.0.0.1:0` and forwards to `upstream` (resolved once, here).
    pub fn start(upstream: impl ToSocketAddrs, config: LinkConfig) -> io::Result<LinkSim> {
        LinkSim::start_on("127.0.0.1:0", upstream, config)
    }

    /// Listens on `listen` and forwards to `upstream` (resolved once, here).
    pub fn start_on(
        listen: impl ToSocketAddrs,
        upstream: impl ToSocketAddrs,
        config: LinkConfig,
    ) -> io::Result<LinkSim> {
        let upstream = upstream.to_socket_addrs()?.next().ok_or_else(|| {
            io::Error::new(ErrorKind::InvalidInput, "the upstream resolves to nothing")
        })?;
        let listener = TcpListener::bind(listen)?;
        let addr = listener.local_addr()?;
        let now = Instant::now();
        let rates = [config.uplink_rate, config.downlink_rate];
        let shared = Arc::new(Shared {
            upstream,
            when_down: config.when_down,
            started: now,
            stop: AtomicBool::new(false),
            latency_ns: AtomicU64::new(duration_ns(config.latency)),
            dirs: [Dir::new(rates[0], now), Dir::new(rates[1], now)],
            link: Mutex::new(Link {
                up: true,
                manual_down: false,
                cut_until: None,
                schedule_start: now,
                windows: config.schedule.windows(),
                window: None,
                up_total: Duration::ZERO,
                since: now,
                rates,
                capacity: [Some(0.0); 2],
                accrued_at: now,
                cuts: 0,
            }),
            conns: Mutex::new(HashMap::new()),
            held: Mutex::new(Vec::new()),
            next_id: AtomicU64::new(0),
            connections: AtomicU64::new(0),
            refused: AtomicU64::new(0),
            held_total: AtomicU64::new(0),
            upstream_errors: AtomicU64::new(0),
            open: AtomicU64::new(0),
        });
        shared.lock_link().next_window();
        shared.reconcile();
        let accept = {
            let shared = shared.clone();
            thread::Builder::new()
                .name("linksim-accept".into())
                .spawn(move || accept_loop(&shared, listener))?
        };
        let control = {
            let shared = shared.clone();
            thread::Builder::new()
                .name("linksim-schedule".into())
                .spawn(move || {
                    while !shared.stop.load(Ordering::Acquire) {
                        shared.reconcile();
                        thread::sleep(Duration::from_millis(5));
                    }
                })?
        };
        Ok(LinkSim {
            shared,
            addr,
            threads: vec![accept, control],
        })
    }

    /// The address clients connect to.
    pub fn addr(&self) -> SocketAddr {
        self.addr
    }

    /// `http://ADDR`, for HTTP clients of the upstream.
    pub fn url(&self) -> String {
        format!("http://{}", self.addr)
    }

    /// The upstream address.
    pub fn upstream(&self) -> SocketAddr {
        self.shared.upstream
    }

    /// Changes the rates (bytes/s, `None`: unshaped) of both directions; takes effect for the
    /// next segment of every connection.
    pub fn set_rate(&self, uplink: Option<u64>, downlink: Option<u64>) {
        let now = Instant::now();
        let mut link = self.shared.lock_link();
        link.accrue(now);
        link.rates = [uplink, downlink];
        for (dir, rate) in self.shared.dirs.iter().zip([uplink, downlink]) {
            lock(&dir.channel).set_rate(rate, now);
        }
    }

    /// Changes the one-way latency of segments read from now on (queued ones keep theirs; the
    /// order of bytes is kept).
    pub fn set_latency(&self, latency: Duration) {
        self.shared
            .latency_ns
            .store(duration_ns(latency), Ordering::Release);
    }

    /// Takes the link down now for `duration` (extending a cut in progress); open connections
    /// are reset.
    pub fn cut_now(&self, duration: Duration) {
        {
            let mut link = self.shared.lock_link();
            let until = Instant::now() + duration;
            link.cut_until = Some(link.cut_until.map_or(until, |u| u.max(until)));
        }
        self.shared.reconcile();
    }

    /// Takes the link down until told otherwise (`false`), or lifts that and any
    /// [`cut_now`](Self::cut_now) (`true`; the schedule still applies).
    pub fn set_link_up(&self, up: bool) {
        {
            let mut link = self.shared.lock_link();
            link.manual_down = !up;
            if up {
                link.cut_until = None;
            }
        }
        self.shared.reconcile();
    }

    /// Replaces the schedule, counted from now.
    pub fn set_schedule(&self, schedule: Schedule) {
        {
            let mut link = self.shared.lock_link();
            link.schedule_start = Instant::now();
            link.windows = schedule.windows();
            link.window = None;
            link.next_window();
        }
        self.shared.reconcile();
    }

    /// Whether the link is up now.
    pub fn is_up(&self) -> bool {
        self.shared.lock_link().up
    }

    /// A snapshot of the counters.
    pub fn stats(&self) -> LinkStats {
        self.shared.stats()
    }

    /// Waits until no forwarded connection is open (every byte counted as forwarded or lost);
    /// `false` on timeout.
    pub fn wait_idle(&self, timeout: Duration) -> bool {
        let deadline = Instant::now() + timeout;
        while self.shared.open.load(Ordering::Acquire) > 0 {
            if Instant::now() >= deadline {
                return false;
            }
            thread::sleep(Duration::from_millis(5));
        }
        true
    }
}

impl Drop for LinkSim {
    fn drop(&mut self) {
        self.shared.stop.store(true, Ordering::Release);
        // Wakes the accept loop.
        let _ = TcpStream::connect_timeout(&self.addr, Duration::from_secs(1));
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
        self.shared.cut_all();
        self.shared.release_held();
    }
}

// ---- shared state ----------------------------------------------------------------------------

#[derive(Debug)]
struct Shared {
    upstream: SocketAddr,
    when_down: DownMode,
    started: Instant,
    stop: AtomicBool,
    latency_ns: AtomicU64,
    /// `[uplink, downlink]`.
    dirs: [Dir; 2],
    link: Mutex<Link>,
    conns: Mutex<HashMap<u64, Arc<Conn>>>,
    held: Mutex<Vec<TcpStream>>,
    next_id: AtomicU64,
    connections: AtomicU64,
    refused: AtomicU64,
    held_total: AtomicU64,
    upstream_errors: AtomicU64,
    open: AtomicU64,
}

/// Up or down, and why; time and capacity accounting.
struct Link {
    up: bool,
    manual_down: bool,
    cut_until: Option<Instant>,
    schedule_start: Instant,
    windows: Box<dyn Iterator<Item = (Duration, Duration)> + Send>,
    /// The current or next window, as instants.
    window: Option<(Instant, Instant)>,
    up_total: Duration,
    /// Start of the current up or down period.
    since: Instant,
    rates: [Option<u64>; 2],
    capacity: [Option<f64>; 2],
    accrued_at: Instant,
    cuts: u64,
}

impl std::fmt::Debug for Link {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Link")
            .field("up", &self.up)
            .field("manual_down", &self.manual_down)
            .field("cut_until", &self.cut_until)
            .field("window", &self.window)
            .field("cuts", &self.cuts)
            .finish_non_exhaustive()
    }
}

impl Link {
    fn next_window(&mut self) {
        let base = self.schedule_start;
        self.window = self.windows.next().map(|(s, e)| (base + s, base + e));
    }

    /// Whether the link should be up at `now` (moving past windows that ended).
    fn wanted_up(&mut self, now: Instant) -> bool {
        while let Some((_, end)) = self.window {
            if end > now {
                break;
            }
            self.next_window();
        }
        if self.cut_until.is_some_and(|u| u <= now) {
            self.cut_until = None;
        }
        let scheduled_down = self.window.is_some_and(|(s, _)| s <= now);
        !(self.manual_down || self.cut_until.is_some() || scheduled_down)
    }

    /// Adds the capacity of the time since the last call.
    fn accrue(&mut self, now: Instant) {
        if self.up {
            let dt = now.saturating_duration_since(self.accrued_at).as_secs_f64();
            for (cap, rate) in self.capacity.iter_mut().zip(self.rates) {
                *cap = match (*cap, rate) {
                    (Some(c), Some(r)) => Some(c + r as f64 * dt),
                    _ => None,
                };
            }
        }
        self.accrued_at = now;
    }

    fn up_time(&self, now: Instant) -> Duration {
        if self.up {
            self.up_total + now.saturating_duration_since(self.since)
        } else {
            self.up_total
        }
    }
}

/// One direction: its channel and counters.
#[derive(Debug)]
struct Dir {
    channel: Mutex<Channel>,
    read: AtomicU64,
    forwarded: AtomicU64,
    lost: AtomicU64,
}

impl Dir {
    fn new(rate: Option<u64>, now: Instant) -> Dir {
        Dir {
            channel: Mutex::new(Channel {
                rate,
                free_at: now,
                epoch: 0,
                changed: (now, 1.0),
            }),
            read: AtomicU64::new(0),
            forwarded: AtomicU64::new(0),
            lost: AtomicU64::new(0),
        }
    }

    fn rate(&self) -> Option<u64> {
        lock(&self.channel).rate
    }

    /// Occupies the channel with `n` bytes: returns when they are through (`true`), or `false`
    /// when the connection died meanwhile.
    fn transmit(&self, n: usize, dead: &AtomicBool) -> bool {
        let (mut done, mut epoch) = {
            let mut ch = lock(&self.channel);
            let Some(rate) = ch.rate.filter(|&r| r > 0) else {
                return true;
            };
            let now = Instant::now();
            let earliest = now.checked_sub(SLACK).unwrap_or(now);
            let start = ch.free_at.max(earliest);
            ch.free_at = start + Duration::from_secs_f64(n as f64 / rate as f64);
            (ch.free_at, ch.epoch)
        };
        loop {
            if dead.load(Ordering::Acquire) {
                return false;
            }
            {
                // A rate changed meanwhile rescales what is left of the wait.
                let ch = lock(&self.channel);
                if ch.epoch != epoch {
                    let (at, factor) = ch.changed;
                    if done > at {
                        done = at + (done - at).mul_f64(factor);
                    }
                    epoch = ch.epoch;
                }
            }
            let now = Instant::now();
            if now >= done {
                return true;
            }
            thread::sleep((done - now).min(Duration::from_millis(10)));
        }
    }
}

/// A shared channel: each segment occupies it for `len / rate`, one after the other.
#[derive(Debug)]
struct Channel {
    rate: Option<u64>,
    /// When the segments already admitted are through.
    free_at: Instant,
    /// Rate changes so far.
    epoch: u64,
    /// The last rate change: when, and the factor (old / new rate) that scales the waits left.
    changed: (Instant, f64),
}

impl Channel {
    fn set_rate(&mut self, rate: Option<u64>, now: Instant) {
        // The backlog admitted at the old rate goes through at the new one.
        let factor = match (self.rate, rate) {
            (Some(old), Some(new)) if new > 0 => old as f64 / new as f64,
            (None, Some(_)) => 1.0,
            _ => 0.0,
        };
        if self.free_at > now {
            self.free_at = now + (self.free_at - now).mul_f64(factor);
        }
        self.rate = rate;
        self.epoch += 1;
        self.changed = (now, factor);
    }
}

impl Shared {
    fn lock_link(&self) -> MutexGuard<'_, Link> {
        lock(&self.link)
    }

    fn latency(&self) -> Duration {
        Duration::from_nanos(self.latency_ns.load(Ordering::Acquire))
    }

    /// Brings the link's state in line with the schedule, cuts and manual setting.
    fn reconcile(&self) {
        let now = Instant::now();
        let mut link = self.lock_link();
        let wanted = link.wanted_up(now);
        if wanted == link.up {
            return;
        }
        link.accrue(now);
        if wanted {
            link.up = true;
            link.since = now;
            link.accrued_at = now;
            drop(link);
            self.release_held();
        } else {
            let up_for = now.saturating_duration_since(link.since);
            link.up_total += up_for;
            link.since = now;
            link.up = false;
            link.cuts += 1;
            // Under the link lock: a connection registers only while the link is up.
            let conns = std::mem::take(&mut *lock(&self.conns));
            drop(link);
            for conn in conns.into_values() {
                self.abort(&conn);
            }
        }
    }

    fn cut_all(&self) {
        let conns = std::mem::take(&mut *lock(&self.conns));
        for conn in conns.into_values() {
            self.abort(&conn);
        }
    }

    fn release_held(&self) {
        for s in std::mem::take(&mut *lock(&self.held)) {
            reset(s);
        }
    }

    /// Closes a connection abruptly: both peers get a reset once its threads are out.
    fn abort(&self, conn: &Conn) {
        if conn.dead.swap(true, Ordering::AcqRel) {
            return;
        }
        for s in &conn.sockets {
            let _ = SockRef::from(s).set_linger(Some(Duration::ZERO));
            // Wakes blocked reads without sending anything.
            let _ = s.shutdown(Shutdown::Read);
        }
        for p in &conn.pipes {
            p.wake.notify_all();
        }
        lock(&self.conns).remove(&conn.id);
    }

    fn stats(&self) -> LinkStats {
        let now = Instant::now();
        let (up_s, link_up, cuts, capacity, rates) = {
            let mut link = self.lock_link();
            link.accrue(now);
            (
                link.up_time(now).as_secs_f64(),
                link.up,
                link.cuts,
                link.capacity,
                link.rates,
            )
        };
        let elapsed_s = now.duration_since(self.started).as_secs_f64();
        let dir = |i: usize| DirStats {
            read: self.dirs[i].read.load(Ordering::Acquire),
            forwarded: self.dirs[i].forwarded.load(Ordering::Acquire),
            lost: self.dirs[i].lost.load(Ordering::Acquire),
            capacity: capacity[i].map(|c| c.round() as u64),
        };
        // Loaded in this order, `lost` and `forwarded` are never ahead of `read` in a snapshot.
        let uplink = dir(0);
        let downlink = dir(1);
        LinkStats {
            elapsed_s,
            up_s,
            uptime_fraction: if elapsed_s > 0.0 {
                (up_s / elapsed_s).min(1.0)
            } else {
                1.0
            },
            link_up,
            connections: self.connections.load(Ordering::Acquire),
            refused: self.refused.load(Ordering::Acquire),
            held: self.held_total.load(Ordering::Acquire),
            upstream_errors: self.upstream_errors.load(Ordering::Acquire),
            open: self.open.load(Ordering::Acquire),
            cuts,
            uplink,
            downlink,
            uplink_rate: rates[0],
            downlink_rate: rates[1],
            latency_ms: self.latency().as_secs_f64() * 1000.0,
        }
    }
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

fn wait<'a, T>(cv: &Condvar, guard: MutexGuard<'a, T>, timeout: Duration) -> MutexGuard<'a, T> {
    match cv.wait_timeout(guard, timeout) {
        Ok((g, _)) => g,
        Err(e) => e.into_inner().0,
    }
}

fn duration_ns(d: Duration) -> u64 {
    u64::try_from(d.as_nanos()).unwrap_or(u64::MAX)
}

/// Drops a socket with a reset rather than a FIN.
fn reset(s: TcpStream) {
    let _ = SockRef::from(&s).set_linger(Some(Duration::ZERO));
    drop(s);
}

// ---- connections -----------------------------------------------------------------------------

/// A forwarded connection.
#[derive(Debug)]
struct Conn {
    id: u64,
    /// `[client, upstream]`; pipe `d` reads `sockets[d]` and writes `sockets[1 - d]`.
    sockets: [TcpStream; 2],
    dead: AtomicBool,
    /// `[uplink, downlink]`.
    pipes: [Pipe; 2],
    /// Reader and writer threads still running.
    workers: AtomicU64,
    /// Closing the connection's last handle ends its count in `open`.
    shared: Arc<Shared>,
}

impl Drop for Conn {
    fn drop(&mut self) {
        self.shared.open.fetch_sub(1, Ordering::AcqRel);
    }
}

/// The queue of one direction of one connection: segments waiting for their release time.
#[derive(Debug, Default)]
struct Pipe {
    q: Mutex<PipeQ>,
    wake: Condvar,
}

#[derive(Debug, Default)]
struct PipeQ {
    segs: VecDeque<(Instant, Vec<u8>)>,
    bytes: usize,
    /// The sender closed its side (after the queued segments).
    eof: bool,
    /// The writer is gone: whatever comes now is lost.
    closed: bool,
}

fn accept_loop(shared: &Arc<Shared>, listener: TcpListener) {
    for stream in listener.incoming() {
        if shared.stop.load(Ordering::Acquire) {
            break;
        }
        let Ok(client) = stream else {
            thread::sleep(Duration::from_millis(10));
            continue;
        };
        if shared.lock_link().up {
            let shared = shared.clone();
            let spawned = thread::Builder::new()
                .name("linksim-conn".into())
                .spawn(move || connect_upstream(shared, client));
            if spawned.is_err() {
                // The stream went down with the closure: nothing to undo.
                continue;
            }
        } else {
            match shared.when_down {
                DownMode::Refuse => {
                    shared.refused.fetch_add(1, Ordering::AcqRel);
                    reset(client);
                }
                DownMode::Blackhole => {
                    shared.held_total.fetch_add(1, Ordering::AcqRel);
                    lock(&shared.held).push(client);
                }
            }
        }
    }
}

fn connect_upstream(shared: Arc<Shared>, client: TcpStream) {
    let upstream = match TcpStream::connect_timeout(&shared.upstream, CONNECT_TIMEOUT) {
        Ok(s) => s,
        Err(_) => {
            shared.upstream_errors.fetch_add(1, Ordering::AcqRel);
            reset(client);
            return;
        }
    };
    let _ = client.set_nodelay(true);
    let _ = upstream.set_nodelay(true);
    shared.connections.fetch_add(1, Ordering::AcqRel);
    shared.open.fetch_add(1, Ordering::AcqRel);
    let conn = Arc::new(Conn {
        id: shared.next_id.fetch_add(1, Ordering::AcqRel),
        sockets: [client, upstream],
        dead: AtomicBool::new(false),
        pipes: Default::default(),
        workers: AtomicU64::new(4),
        shared: shared.clone(),
    });
    {
        let link = shared.lock_link();
        if link.up {
            lock(&shared.conns).insert(conn.id, conn.clone());
        } else {
            drop(link);
            shared.abort(&conn);
            return;
        }
    }
    let mut workers = Vec::new();
    for d in 0..2 {
        for writer in [false, true] {
            let conn = conn.clone();
            workers.push(move || {
                if writer {
                    write_pipe(&conn, d);
                } else {
                    read_pipe(&conn, d);
                }
                if conn.workers.fetch_sub(1, Ordering::AcqRel) == 1 {
                    lock(&conn.shared.conns).remove(&conn.id);
                }
            });
        }
    }
    let last = workers.pop().expect("four workers");
    for w in workers {
        if thread::Builder::new()
            .name("linksim-pipe".into())
            .spawn(w)
            .is_err()
        {
            conn.shared.abort(&conn);
            if conn.workers.fetch_sub(1, Ordering::AcqRel) == 1 {
                lock(&conn.shared.conns).remove(&conn.id);
            }
        }
    }
    last();
}

/// Reads segments from the sending side of direction `d`, passes them through the channel and
/// queues them with their release time.
fn read_pipe(conn: &Conn, d: usize) {
    let shared = &conn.shared;
    let dir = &shared.dirs[d];
    let pipe = &conn.pipes[d];
    let Ok(mut src) = conn.sockets[d].try_clone() else {
        shared.abort(conn);
        return;
    };
    let _ = src.set_read_timeout(Some(POLL));
    let mut buf = vec![0u8; FAST_SEGMENT];
    loop {
        if conn.dead.load(Ordering::Acquire) {
            return;
        }
        let rate = dir.rate();
        // Back-pressure: at most about two bandwidth-delay products queued.
        {
            let bdp = rate.map_or(FAST_RATE, |r| r as f64) * shared.latency().as_secs_f64();
            let limit = (256 * 1024) as f64 + 2.0 * bdp;
            let q = lock(&pipe.q);
            if q.bytes as f64 >= limit && !q.closed {
                drop(wait(&pipe.wake, q, POLL));
                continue;
            }
            if q.closed {
                return;
            }
        }
        let seg = if rate.is_some() {
            SEGMENT
        } else {
            FAST_SEGMENT
        };
        match src.read(&mut buf[..seg]) {
            Ok(0) => {
                let mut q = lock(&pipe.q);
                q.eof = true;
                pipe.wake.notify_all();
                return;
            }
            Ok(n) => {
                dir.read.fetch_add(n as u64, Ordering::AcqRel);
                if !dir.transmit(n, &conn.dead) {
                    dir.lost.fetch_add(n as u64, Ordering::AcqRel);
                    return;
                }
                let at = Instant::now() + shared.latency();
                let mut q = lock(&pipe.q);
                if q.closed {
                    dir.lost.fetch_add(n as u64, Ordering::AcqRel);
                    return;
                }
                q.bytes += n;
                q.segs.push_back((at, buf[..n].to_vec()));
                pipe.wake.notify_all();
            }
            Err(e) if is_wait(&e) => {}
            Err(_) => {
                shared.abort(conn);
                return;
            }
        }
    }
}

/// Writes the queued segments of direction `d` to its receiving side at their release times.
fn write_pipe(conn: &Conn, d: usize) {
    let shared = &conn.shared;
    let dir = &shared.dirs[d];
    let pipe = &conn.pipes[d];
    let dst = conn.sockets[1 - d].try_clone();
    if let Ok(dst) = &dst {
        let _ = dst.set_write_timeout(Some(POLL));
    }
    'outer: while let Ok(mut dst) = dst.as_ref() {
        let seg = {
            let mut q = lock(&pipe.q);
            loop {
                if conn.dead.load(Ordering::Acquire) {
                    break 'outer;
                }
                let now = Instant::now();
                match q.segs.front() {
                    Some((at, _)) if *at <= now => {
                        let (_, seg) = q.segs.pop_front().expect("a front segment");
                        q.bytes -= seg.len();
                        pipe.wake.notify_all();
                        break seg;
                    }
                    Some((at, _)) => {
                        let wait_for = (*at - now).min(POLL);
                        q = wait(&pipe.wake, q, wait_for);
                    }
                    None if q.eof => {
                        let _ = dst.shutdown(Shutdown::Write);
                        break 'outer;
                    }
                    None => {
                        q = wait(&pipe.wake, q, POLL);
                    }
                }
            }
        };
        let mut off = 0;
        while off < seg.len() {
            if conn.dead.load(Ordering::Acquire) {
                dir.lost
                    .fetch_add((seg.len() - off) as u64, Ordering::AcqRel);
                break 'outer;
            }
            match dst.write(&seg[off..]) {
                Ok(0) => {
                    dir.lost
                        .fetch_add((seg.len() - off) as u64, Ordering::AcqRel);
                    shared.abort(conn);
                    break 'outer;
                }
                Ok(n) => {
                    off += n;
                    dir.forwarded.fetch_add(n as u64, Ordering::AcqRel);
                }
                Err(e) if is_wait(&e) => {}
                Err(_) => {
                    dir.lost
                        .fetch_add((seg.len() - off) as u64, Ordering::AcqRel);
                    shared.abort(conn);
                    break 'outer;
                }
            }
        }
    }
    if dst.is_err() {
        shared.abort(conn);
    }
    // Whatever is still queued, or comes later, is lost.
    let mut q = lock(&pipe.q);
    q.closed = true;
    dir.lost.fetch_add(q.bytes as u64, Ordering::AcqRel);
    q.bytes = 0;
    q.segs.clear();
    pipe.wake.notify_all();
}

fn is_wait(e: &io::Error) -> bool {
    matches!(
        e.kind(),
        ErrorKind::WouldBlock | ErrorKind::TimedOut | ErrorKind::Interrupted
    )
}
