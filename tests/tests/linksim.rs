//! The link simulator (`eds_tests::linksim`, `eds-linksim`) against local TCP servers started
//! here: shaped throughput, added latency, scheduled cuts, refuse and blackhole modes, a rate
//! changed while traffic flows, counters that add up, the CLI; and `eds push` to a real
//! `eds-cloud serve` through a cut, shaped link, repeated until it completes.
//!
//! Timing asserts are loose (the machine may be loaded): rates within ±10 % over seconds,
//! latency as a lower bound; the rest are counts and orderings.

use std::io::{BufRead, BufReader, ErrorKind, Read, Write};
use std::net::{Shutdown, SocketAddr, TcpListener, TcpStream};
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::thread;
use std::time::{Duration, Instant};

use eds_tests::bin;
use eds_tests::ingest::*;
use eds_tests::linksim::{DownMode, LinkConfig, LinkSim, Schedule};

// ---- local servers ---------------------------------------------------------------------------

/// What a local server saw: connections, and bytes received per connection.
#[derive(Debug, Default)]
struct Seen {
    accepted: AtomicU64,
    per_conn: Mutex<Vec<Arc<AtomicU64>>>,
}

impl Seen {
    fn received(&self) -> u64 {
        lock(&self.per_conn)
            .iter()
            .map(|c| c.load(Ordering::Acquire))
            .sum()
    }

    fn conn(&self, i: usize) -> u64 {
        lock(&self.per_conn)
            .get(i)
            .map_or(0, |c| c.load(Ordering::Acquire))
    }
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

/// What a local server does with each connection.
#[derive(Debug, Clone, Copy)]
enum Role {
    /// Writes back what it reads.
    Echo,
    /// Reads and counts.
    Sink,
    /// Writes without end (and reads nothing).
    Source,
}

/// Starts a local server; it runs until the test process ends.
fn server(role: Role) -> (SocketAddr, Arc<Seen>) {
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = listener.local_addr().unwrap();
    let seen = Arc::new(Seen::default());
    let s = seen.clone();
    thread::spawn(move || {
        for stream in listener.incoming() {
            let Ok(mut stream) = stream else { continue };
            s.accepted.fetch_add(1, Ordering::AcqRel);
            let count = Arc::new(AtomicU64::new(0));
            lock(&s.per_conn).push(count.clone());
            thread::spawn(move || {
                let _ = stream.set_nodelay(true);
                let mut buf = vec![0u8; 16 * 1024];
                match role {
                    Role::Echo | Role::Sink => loop {
                        match stream.read(&mut buf) {
                            Ok(0) | Err(_) => break,
                            Ok(n) => {
                                count.fetch_add(n as u64, Ordering::AcqRel);
                                if matches!(role, Role::Echo)
                                    && stream.write_all(&buf[..n]).is_err()
                                {
                                    break;
                                }
                            }
                        }
                    },
                    Role::Source => {
                        buf.fill(0x5a);
                        while stream.write_all(&buf[..1024]).is_ok() {}
                    }
                }
                let _ = stream.shutdown(Shutdown::Write);
            });
        }
    });
    (addr, seen)
}

/// Writes 1 KiB blocks to `stream` until it fails or `stop` is set; returns bytes written.
fn keep_writing(mut stream: TcpStream, stop: Arc<AtomicBool>) -> thread::JoinHandle<u64> {
    thread::spawn(move || {
        let _ = stream.set_write_timeout(Some(Duration::from_millis(200)));
        let block = [0xa5u8; 1024];
        let mut sent = 0u64;
        while !stop.load(Ordering::Acquire) {
            match stream.write(&block) {
                Ok(0) => break,
                Ok(n) => sent += n as u64,
                Err(e) if matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut) => {}
                Err(_) => break,
            }
        }
        sent
    })
}

/// Reads `stream` until EOF or an error, counting into `count`; returns how it ended.
fn keep_reading(mut stream: TcpStream, count: Arc<AtomicU64>) -> thread::JoinHandle<String> {
    thread::spawn(move || {
        let mut buf = vec![0u8; 16 * 1024];
        loop {
            match stream.read(&mut buf) {
                Ok(0) => return "eof".to_owned(),
                Ok(n) => {
                    count.fetch_add(n as u64, Ordering::AcqRel);
                }
                Err(e) if matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut) => {
                    return "timeout".to_owned()
                }
                Err(e) => return format!("error: {e}"),
            }
        }
    })
}

/// Polls `cond` every 5 ms until it holds (`true`) or `timeout` passes (`false`).
fn wait_for(timeout: Duration, mut cond: impl FnMut() -> bool) -> bool {
    let deadline = Instant::now() + timeout;
    while !cond() {
        if Instant::now() >= deadline {
            return false;
        }
        thread::sleep(Duration::from_millis(5));
    }
    true
}

/// Bytes per second of a growing counter over `window`, starting once it is above zero.
fn measure(window: Duration, counter: impl Fn() -> u64) -> f64 {
    assert!(
        wait_for(Duration::from_secs(5), || counter() > 0),
        "no byte arrived"
    );
    let (t0, c0) = (Instant::now(), counter());
    thread::sleep(window);
    let (t1, c1) = (Instant::now(), counter());
    (c1 - c0) as f64 / (t1 - t0).as_secs_f64()
}

/// One request/response through an echo server: time until all `n` bytes are back.
fn round_trip(stream: &mut TcpStream, n: usize) -> Duration {
    let msg = vec![7u8; n];
    let mut back = vec![0u8; n];
    let t = Instant::now();
    stream.write_all(&msg).unwrap();
    stream.read_exact(&mut back).unwrap();
    t.elapsed()
}

fn within(measured: f64, rate: f64, tolerance: f64) -> bool {
    (measured - rate).abs() <= rate * tolerance
}

// ---- the simulator ---------------------------------------------------------------------------

#[test]
fn throughput_follows_the_shaped_rates_and_connections_share_a_direction() {
    let (sink, sunk) = server(Role::Sink);
    let (source, _) = server(Role::Source);
    let up_rate = 100_000u64;
    let down_rate = 60_000u64;
    // Latency on top: it delays bytes, it does not slow them down.
    let config = LinkConfig {
        uplink_rate: Some(up_rate),
        downlink_rate: Some(down_rate),
        latency: Duration::from_millis(100),
        ..LinkConfig::default()
    };
    let up = LinkSim::start(sink, config.clone()).unwrap();
    let down = LinkSim::start(source, config).unwrap();

    let stop = Arc::new(AtomicBool::new(false));
    let writers: Vec<_> = (0..2)
        .map(|_| keep_writing(TcpStream::connect(up.addr()).unwrap(), stop.clone()))
        .collect();
    let got = Arc::new(AtomicU64::new(0));
    let downstream = TcpStream::connect(down.addr()).unwrap();
    downstream
        .set_read_timeout(Some(Duration::from_secs(10)))
        .unwrap();
    let reader = keep_reading(downstream, got.clone());

    let window = Duration::from_secs(3);
    let measured_up = thread::scope(|s| {
        let d = s.spawn(|| measure(window, || got.load(Ordering::Acquire)));
        let u = measure(window, || sunk.received());
        (u, d.join().unwrap())
    });
    let (measured_up, measured_down) = measured_up;
    let (a, b) = (sunk.conn(0), sunk.conn(1));
    println!(
        "uplink {measured_up:.0} B/s over 2 connections ({a} + {b} bytes) at {up_rate} B/s \
         ({:+.1} %); downlink {measured_down:.0} B/s at {down_rate} B/s ({:+.1} %)",
        (measured_up / up_rate as f64 - 1.0) * 100.0,
        (measured_down / down_rate as f64 - 1.0) * 100.0,
    );
    assert!(within(measured_up, up_rate as f64, 0.10), "{measured_up}");
    assert!(
        within(measured_down, down_rate as f64, 0.10),
        "{measured_down}"
    );
    // Both uplink connections got a fair part of the one channel.
    assert!(
        a.min(b) * 4 >= (a + b),
        "unfair split of the uplink: {a} / {b}"
    );

    stop.store(true, Ordering::Release);
    drop(up);
    drop(down);
    for w in writers {
        w.join().unwrap();
    }
    reader.join().unwrap();
}

#[test]
fn latency_adds_to_a_round_trip() {
    let (echo, _) = server(Role::Echo);
    let latency = Duration::from_millis(150);
    let sim = LinkSim::start(
        echo,
        LinkConfig {
            latency,
            ..LinkConfig::default()
        },
    )
    .unwrap();
    let mut c = TcpStream::connect(sim.addr()).unwrap();
    c.set_nodelay(true).unwrap();
    let slow: Vec<Duration> = (0..3).map(|_| round_trip(&mut c, 100)).collect();
    sim.set_latency(Duration::ZERO);
    // Segments already queued keep their latency: the first answer may still carry it.
    let _ = round_trip(&mut c, 100);
    let fast = round_trip(&mut c, 100);
    println!("round trips at {latency:?} one way: {slow:?}; at 0: {fast:?}");
    for rt in &slow {
        assert!(*rt >= 2 * latency, "{rt:?} < 2 × {latency:?}");
    }
    assert!(fast < *slow.iter().min().unwrap(), "{fast:?} vs {slow:?}");
}

#[test]
fn a_scheduled_cut_resets_open_connections_and_later_ones_work() {
    let (echo, seen) = server(Role::Echo);
    let sim = LinkSim::start(
        echo,
        LinkConfig {
            latency: Duration::from_millis(50),
            schedule: Schedule::Windows(vec![(
                Duration::from_millis(700),
                Duration::from_millis(500),
            )]),
            ..LinkConfig::shaped(50_000)
        },
    )
    .unwrap();
    // A transfer running into the cut.
    let c = TcpStream::connect(sim.addr()).unwrap();
    c.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
    let stop = Arc::new(AtomicBool::new(false));
    let writer = keep_writing(c.try_clone().unwrap(), stop.clone());
    let echoed = Arc::new(AtomicU64::new(0));
    let ended = keep_reading(c, echoed.clone()).join().unwrap();
    stop.store(true, Ordering::Release);
    let written = writer.join().unwrap();
    let at_cut = sim.stats();
    println!(
        "cut transfer: {written} bytes written, {} echoed, ended with {ended}; {at_cut:?}",
        echoed.load(Ordering::Acquire)
    );
    assert!(ended != "timeout", "the cut left the connection open");
    assert!(
        echoed.load(Ordering::Acquire) > 0,
        "nothing came through before the cut"
    );
    assert_eq!(at_cut.cuts, 1);

    // After the window the link is up again and a new connection works.
    assert!(wait_for(Duration::from_secs(5), || sim.is_up()));
    let mut c = TcpStream::connect(sim.addr()).unwrap();
    c.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
    let rt = round_trip(&mut c, 2000);
    drop(c);
    assert!(sim.wait_idle(Duration::from_secs(5)));
    let s = sim.stats();
    println!("after the cut: round trip {rt:?}; {s:?}");
    assert_eq!(s.cuts, 1);
    assert_eq!(s.connections, 2);
    assert_eq!(seen.accepted.load(Ordering::Acquire), 2);
    assert!(s.uptime_fraction < 1.0 && s.uptime_fraction > 0.0, "{s:?}");
}

/// Connects and reports how a read of the answer to a small request ended within `wait`.
fn probe(addr: SocketAddr, wait: Duration) -> String {
    let Ok(mut c) = TcpStream::connect(addr) else {
        return "connect refused".to_owned();
    };
    c.set_read_timeout(Some(wait)).unwrap();
    let _ = c.write_all(b"ping");
    let mut buf = [0u8; 4];
    match c.read(&mut buf) {
        Ok(0) => "eof".to_owned(),
        Ok(_) => "answer".to_owned(),
        Err(e) if matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut) => {
            "timeout".to_owned()
        }
        Err(e) => format!("error: {e}"),
    }
}

#[test]
fn a_down_link_refuses_or_holds_new_connections() {
    // Refuse: the client is reset at once, the upstream sees nothing.
    let (echo, seen) = server(Role::Echo);
    let sim = LinkSim::start(echo, LinkConfig::default()).unwrap();
    assert_eq!(probe(sim.addr(), Duration::from_secs(5)), "answer");
    sim.set_link_up(false);
    let t = Instant::now();
    let refused = probe(sim.addr(), Duration::from_secs(5));
    let took = t.elapsed();
    println!("refuse mode while down: {refused} after {took:?}");
    assert!(refused != "answer" && refused != "timeout", "{refused}");
    sim.set_link_up(true);
    assert_eq!(probe(sim.addr(), Duration::from_secs(5)), "answer");
    let s = sim.stats();
    assert_eq!(
        (s.refused, s.held, s.connections, s.cuts),
        (1, 0, 2, 1),
        "{s:?}"
    );
    assert_eq!(seen.accepted.load(Ordering::Acquire), 2);

    // Blackhole: accepted, never answered; reset when the link comes back.
    let (echo, seen) = server(Role::Echo);
    let sim = LinkSim::start(
        echo,
        LinkConfig {
            when_down: DownMode::Blackhole,
            ..LinkConfig::default()
        },
    )
    .unwrap();
    sim.set_link_up(false);
    let held = probe(sim.addr(), Duration::from_millis(600));
    println!("blackhole mode while down: {held}");
    assert_eq!(held, "timeout");
    let mut c = TcpStream::connect(sim.addr()).unwrap();
    c.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
    c.write_all(b"ping").unwrap();
    assert!(wait_for(Duration::from_secs(5), || sim.stats().held == 2));
    sim.set_link_up(true);
    let mut buf = [0u8; 4];
    let after = c.read(&mut buf);
    println!("held connection once the link is up: {after:?}");
    assert!(matches!(after, Ok(0) | Err(_)), "{after:?}");
    if let Err(e) = &after {
        assert!(
            !matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut),
            "{e}"
        );
    }
    assert_eq!(probe(sim.addr(), Duration::from_secs(5)), "answer");
    let s = sim.stats();
    assert_eq!((s.refused, s.held, s.connections), (0, 2, 1), "{s:?}");
    assert_eq!(seen.accepted.load(Ordering::Acquire), 1);
}

#[test]
fn a_rate_changed_while_traffic_flows_takes_effect() {
    let (sink, sunk) = server(Role::Sink);
    let slow = 20_000u64;
    let fast = 200_000u64;
    let sim = LinkSim::start(
        sink,
        LinkConfig {
            uplink_rate: Some(slow),
            ..LinkConfig::default()
        },
    )
    .unwrap();
    let stop = Arc::new(AtomicBool::new(false));
    let writer = keep_writing(TcpStream::connect(sim.addr()).unwrap(), stop.clone());
    let before = measure(Duration::from_secs(1), || sunk.received());
    // Docking: from a radio's rate to a faster one, the transfer going on.
    sim.set_rate(Some(fast), None);
    thread::sleep(Duration::from_millis(100));
    let after = measure(Duration::from_secs(1), || sunk.received());
    println!("{before:.0} B/s at {slow} B/s, then {after:.0} B/s at {fast} B/s");
    assert!(within(before, slow as f64, 0.25), "{before}");
    assert!(after > 5.0 * before, "{after} vs {before}");
    sim.set_rate(None, None);
    thread::sleep(Duration::from_millis(100));
    let unshaped = measure(Duration::from_millis(500), || sunk.received());
    println!("unshaped: {unshaped:.0} B/s");
    assert!(unshaped > after, "{unshaped} vs {after}");
    stop.store(true, Ordering::Release);
    drop(sim);
    writer.join().unwrap();
}

#[test]
fn counters_add_up_through_a_clean_close_and_a_cut() {
    let (echo, seen) = server(Role::Echo);
    let sim = LinkSim::start(
        echo,
        LinkConfig {
            latency: Duration::from_millis(100),
            ..LinkConfig::shaped(100_000)
        },
    )
    .unwrap();

    // A clean transfer: everything forwarded, nothing lost.
    let n = 30_000usize;
    let mut c = TcpStream::connect(sim.addr()).unwrap();
    c.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    let data = pseudo_random("linksim-clean", n);
    let w = {
        let mut c = c.try_clone().unwrap();
        let data = data.clone();
        thread::spawn(move || {
            c.write_all(&data).unwrap();
            c.shutdown(Shutdown::Write).unwrap();
        })
    };
    let mut back = Vec::new();
    c.read_to_end(&mut back).unwrap();
    w.join().unwrap();
    assert!(back == data, "the echo differs ({} bytes back)", back.len());
    drop(c);
    assert!(sim.wait_idle(Duration::from_secs(5)));
    let s = sim.stats();
    println!("clean: {s:?}");
    assert_eq!(s.uplink.read, n as u64);
    assert_eq!(s.uplink.forwarded, n as u64);
    assert_eq!(s.downlink.forwarded, n as u64);
    assert_eq!((s.uplink.lost, s.downlink.lost), (0, 0));
    assert_eq!(seen.received(), n as u64);

    // A transfer cut with bytes queued (100 ms of latency keeps some always in flight).
    let c = TcpStream::connect(sim.addr()).unwrap();
    c.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
    let stop = Arc::new(AtomicBool::new(false));
    let writer = keep_writing(c.try_clone().unwrap(), stop.clone());
    let echoed = Arc::new(AtomicU64::new(0));
    let reader = keep_reading(c, echoed.clone());
    assert!(wait_for(Duration::from_secs(5), || {
        echoed.load(Ordering::Acquire) > 20_000
    }));
    sim.cut_now(Duration::from_millis(200));
    let ended = reader.join().unwrap();
    stop.store(true, Ordering::Release);
    let written = writer.join().unwrap();
    assert!(sim.wait_idle(Duration::from_secs(5)));
    let s = sim.stats();
    println!(
        "cut: ended with {ended}, {written} written, {} echoed; {s:?}",
        echoed.load(Ordering::Acquire)
    );
    // A reset (the client's writer may take the error, its reader then sees an EOF).
    assert!(ended != "timeout", "{ended}");
    assert_eq!(s.cuts, 1);
    assert_eq!(s.open, 0);
    for d in [s.uplink, s.downlink] {
        assert_eq!(d.read, d.forwarded + d.lost, "{d:?}");
        assert_eq!(d.in_flight(), 0);
    }
    assert!(s.uplink.lost + s.downlink.lost > 0, "{s:?}");
    assert!(s.uplink.read <= n as u64 + written);
    // The upstream got at most what was forwarded to it; the client at most what came back.
    assert!(seen.received() <= s.uplink.forwarded);
    assert!(n as u64 + echoed.load(Ordering::Acquire) <= s.downlink.forwarded);
    // Shaped all along: the capacity is the rate times the time up.
    let cap = s.uplink.capacity.unwrap() as f64;
    assert!(within(cap, 100_000.0 * s.up_s, 0.01), "{cap} vs {}", s.up_s);
}

#[test]
fn seeded_random_schedules_repeat() {
    let s = Schedule::Random {
        seed: 7,
        up: Duration::from_secs(2),
        down: Duration::from_millis(500),
    };
    let a: Vec<_> = s.windows().take(20).collect();
    let b: Vec<_> = s.windows().take(20).collect();
    assert_eq!(a, b);
    let mut last_end = Duration::ZERO;
    for &(start, end) in &a {
        assert!(start >= last_end + Duration::from_secs(1), "{a:?}");
        let len = end - start;
        assert!(len >= Duration::from_millis(250) && len <= Duration::from_millis(750));
        last_end = end;
    }
    let other: Vec<_> = Schedule::Random {
        seed: 8,
        up: Duration::from_secs(2),
        down: Duration::from_millis(500),
    }
    .windows()
    .take(20)
    .collect();
    assert_ne!(a, other);
    let periodic: Vec<_> = Schedule::Periodic {
        up: Duration::from_millis(1500),
        down: Duration::from_millis(500),
    }
    .windows()
    .take(2)
    .collect();
    assert_eq!(
        periodic,
        [
            (Duration::from_millis(1500), Duration::from_millis(2000)),
            (Duration::from_millis(3500), Duration::from_millis(4000)),
        ]
    );
}

// ---- the CLI ---------------------------------------------------------------------------------

#[test]
fn the_cli_forwards_follows_its_control_file_and_prints_its_counters() {
    let (echo, _) = server(Role::Echo);
    let tmp = tempfile::tempdir().unwrap();
    let control = tmp.path().join("link.txt");
    std::fs::write(&control, "rate_bps=50000 latency_ms=20\n").unwrap();
    let mut child = Command::new(bin("eds-linksim"))
        .args(["--listen", "127.0.0.1:0", "--upstream", &echo.to_string()])
        .args(["--rate-bps", "100000", "--control"])
        .arg(&control)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start eds-linksim");
    let mut out = BufReader::new(child.stdout.take().unwrap());
    let mut line = String::new();
    out.read_line(&mut line).unwrap();
    let addr: SocketAddr = line
        .strip_prefix("listening on ")
        .unwrap_or_else(|| panic!("{line:?}"))
        .trim()
        .parse()
        .unwrap();
    assert_eq!(probe(addr, Duration::from_secs(5)), "answer");

    std::fs::write(&control, "up=false\n").unwrap();
    assert!(wait_for(Duration::from_secs(5), || {
        probe(addr, Duration::from_secs(2)) != "answer"
    }));
    std::fs::write(&control, "up=true rate_bps=none\n").unwrap();
    assert!(wait_for(Duration::from_secs(5), || {
        probe(addr, Duration::from_secs(2)) == "answer"
    }));

    drop(child.stdin.take());
    let mut rest = String::new();
    out.read_to_string(&mut rest).unwrap();
    let status = child.wait().unwrap();
    let mut err = String::new();
    child
        .stderr
        .take()
        .unwrap()
        .read_to_string(&mut err)
        .unwrap();
    println!("stats: {rest}stderr:\n{err}");
    assert!(status.success(), "{status}\n{err}");
    let v: serde_json::Value = serde_json::from_str(rest.trim()).unwrap();
    assert!(v["cuts"].as_u64().unwrap() >= 1, "{v}");
    assert!(v["refused"].as_u64().unwrap() >= 1, "{v}");
    assert!(v["connections"].as_u64().unwrap() >= 2, "{v}");
    assert!(v["uplink_rate"].is_null(), "{v}");
    assert_eq!(v["latency_ms"], 20.0, "{v}");
    assert!(v["uplink"]["forwarded"].as_u64().unwrap() >= 8, "{v}");

    // SIGTERM also prints the counters.
    let mut child = Command::new(bin("eds-linksim"))
        .args(["--upstream", &echo.to_string(), "--rate-bps", "1000"])
        .args(["--cut-every-s", "2", "--cut-for-s", "0.5", "--seed", "3"])
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    let mut out = BufReader::new(child.stdout.take().unwrap());
    let mut line = String::new();
    out.read_line(&mut line).unwrap();
    assert!(line.starts_with("listening on 127.0.0.1:"), "{line}");
    // Standard input at /dev/null does not stop it.
    thread::sleep(Duration::from_millis(300));
    assert!(child.try_wait().unwrap().is_none(), "it stopped on its own");
    let kill = Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(kill.success());
    let mut rest = String::new();
    out.read_to_string(&mut rest).unwrap();
    assert!(child.wait().unwrap().success());
    let v: serde_json::Value = serde_json::from_str(rest.trim()).unwrap();
    assert_eq!(v["uplink_rate"], 1000, "{v}");
}

// ---- eds push through the simulator ----------------------------------------------------------

const DEVICE: &str = "linksim-rig-1";

#[test]
fn eds_push_through_a_cut_shaped_link_completes_with_every_record() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let db = dir.join("ledger");
    let key = eds_shared::keys::generate();
    let records = 300u64;
    let hashes = build_ledger(&db, &key, DEVICE, records, "linksim", |i| match i {
        150 => Some(pseudo_random("linksim-big", 250_000)),
        _ if i % 60 == 7 => Some(pseudo_random(&format!("linksim-{i}"), 30_000)),
        _ => None,
    });
    let config = write_config(
        &dir.join("cloud.toml"),
        &dir.join("cloud.key"),
        &local_store(&dir.join("store")),
        &[(DEVICE, &pubkey_hex(&key))],
        "",
    );
    let cloud = Cloud::start(&config, &dir.join("cloud.log"));
    let upstream = cloud.url.trim_start_matches("http://").to_owned();
    let rate = 200_000u64;
    let sim = LinkSim::start(
        upstream.as_str(),
        LinkConfig {
            latency: Duration::from_millis(20),
            schedule: Schedule::Periodic {
                up: Duration::from_millis(1500),
                down: Duration::from_millis(500),
            },
            ..LinkConfig::shaped(rate)
        },
    )
    .unwrap();

    let t = Instant::now();
    let mut runs = Vec::new();
    loop {
        let p = push(
            &db,
            &sim.url(),
            &["--batch-records", "50", "--chunk-bytes", "65536"],
        );
        runs.push(p.code);
        if p.code == 0 {
            break;
        }
        assert_eq!(p.code, 2, "{p:?}\ncloud log:\n{}", cloud.log());
        assert!(
            runs.len() < 30 && t.elapsed() < Duration::from_secs(120),
            "no complete push in {runs:?}: {p:?}"
        );
    }
    let took = t.elapsed();
    let s = sim.stats();
    println!(
        "eds push through {rate} B/s with a 0.5 s cut every 2 s: exit codes {runs:?} in {took:?}; \
         {} cuts, uptime {:.2}, uplink {} bytes forwarded, {} lost, goodput (forwarded / \
         capacity) {:.2}; {s:?}",
        s.cuts,
        s.uptime_fraction,
        s.uplink.forwarded,
        s.uplink.lost,
        s.uplink_goodput(s.uplink.forwarded).unwrap_or(0.0),
    );
    assert!(s.cuts >= 1, "the push did not meet a cut: {s:?}");

    // The cloud (asked directly) holds every record of the ledger, in order, once.
    let head = cloud_head(&cloud.url, DEVICE).expect("a head");
    assert_eq!(head["records"], records, "{head}");
    assert_eq!(head["record_hash"], hex::encode(hashes.last().unwrap()));
    let stored: Vec<[u8; 32]> = cloud_records(&cloud.url, DEVICE)
        .iter()
        .map(|r| eds_shared::sign::record_hash(r))
        .collect();
    assert!(
        stored == hashes,
        "the cloud's records differ from the ledger's"
    );
}
