//! `eds-linksim`: the link simulator of `eds_tests::linksim` as a process, for demos and
//! benchmarks. A loopback TCP proxy shaping rate and latency and cutting connections on a
//! schedule; e.g. between `eds push` and `eds-cloud serve`:
//!
//! ```text
//! eds-linksim --upstream 127.0.0.1:8080 --rate-bps 38400 --latency-ms 200 \
//!     --cut-every-s 30 --cut-for-s 5 --control link.txt
//! ```
//!
//! It prints `listening on 127.0.0.1:PORT` on stdout, then runs until SIGTERM, SIGINT or the
//! end of its standard input (not when that is `/dev/null`), and prints one JSON line of its
//! counters (`LinkStats`) before it exits.
//!
//! Rates are in bytes per second. `--control FILE` is read every 100 ms; when its content
//! changes, its `key=value` settings (separated by spaces or new lines, `#` starts a comment)
//! apply at once: `rate_bps=N` (both directions, unless `down_rate_bps` is given too;
//! 0 or `none`: unshaped), `down_rate_bps=N`, `latency_ms=N`, `up=true|false`.

use std::io::{BufRead, Write};
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::mpsc;
use std::time::Duration;

use anyhow::{bail, Context, Result};
use clap::Parser;
use eds_tests::linksim::{DownMode, LinkConfig, LinkSim, Schedule};
use signal_hook::consts::{SIGINT, SIGTERM};

/// A loopback TCP proxy that shapes rate and latency and cuts connections on a schedule.
#[derive(Debug, Parser)]
#[command(name = "eds-linksim")]
struct Args {
    /// Address to listen on.
    #[arg(long, default_value = "127.0.0.1:0")]
    listen: String,
    /// Address to forward to, HOST:PORT.
    #[arg(long)]
    upstream: String,
    /// Uplink rate (client → upstream) in bytes per second; also the downlink's unless
    /// --down-rate-bps is given. 0 or absent: unshaped.
    #[arg(long, default_value_t = 0)]
    rate_bps: u64,
    /// Downlink rate (upstream → client) in bytes per second; 0: unshaped.
    #[arg(long)]
    down_rate_bps: Option<u64>,
    /// One-way latency in milliseconds, both directions.
    #[arg(long, default_value_t = 0)]
    latency_ms: u64,
    /// A cut starts every X seconds (the link is up for X − Y, then down for Y).
    #[arg(long, requires = "cut_for_s")]
    cut_every_s: Option<f64>,
    /// Length of each cut in seconds.
    #[arg(long, requires = "cut_every_s")]
    cut_for_s: Option<f64>,
    /// Random cuts instead of periodic ones, from this seed: up and down times drawn around
    /// the means given by --cut-every-s and --cut-for-s (±50 %).
    #[arg(long, requires = "cut_every_s")]
    seed: Option<u64>,
    /// Hold connections opened while the link is down (accepted, never forwarded) instead of
    /// resetting them.
    #[arg(long)]
    blackhole: bool,
    /// A settings file read every 100 ms (see the top of this help).
    #[arg(long)]
    control: Option<PathBuf>,
    /// Also print the JSON counters every N seconds.
    #[arg(long)]
    stats_every_s: Option<f64>,
}

fn rate(bps: u64) -> Option<u64> {
    (bps > 0).then_some(bps)
}

fn secs(s: f64, what: &str) -> Result<Duration> {
    Duration::try_from_secs_f64(s).with_context(|| format!("{what}: not a duration: {s}"))
}

fn schedule(a: &Args) -> Result<Schedule> {
    let (Some(every), Some(down)) = (a.cut_every_s, a.cut_for_s) else {
        return Ok(Schedule::Always);
    };
    let every = secs(every, "--cut-every-s")?;
    let down = secs(down, "--cut-for-s")?;
    if down > every {
        bail!("--cut-for-s must not be longer than --cut-every-s");
    }
    let up = every - down;
    Ok(match a.seed {
        Some(seed) => Schedule::Random { seed, up, down },
        None => Schedule::Periodic { up, down },
    })
}

/// One change read from the control file.
#[derive(Debug, Default, PartialEq)]
struct Control {
    rate: Option<Option<u64>>,
    down_rate: Option<Option<u64>>,
    latency: Option<Duration>,
    up: Option<bool>,
}

fn parse_control(text: &str) -> Result<Control> {
    let mut c = Control::default();
    for word in text
        .lines()
        .map(|l| l.split('#').next().unwrap_or(""))
        .flat_map(str::split_whitespace)
    {
        let (key, value) = word
            .split_once('=')
            .with_context(|| format!("{word:?}: not key=value"))?;
        let parse_rate = |v: &str| -> Result<Option<u64>> {
            if v == "none" {
                return Ok(None);
            }
            Ok(rate(v.parse().with_context(|| format!("{key}={v}"))?))
        };
        match key {
            "rate_bps" => c.rate = Some(parse_rate(value)?),
            "down_rate_bps" => c.down_rate = Some(parse_rate(value)?),
            "latency_ms" => {
                let ms: u64 = value.parse().with_context(|| format!("{key}={value}"))?;
                c.latency = Some(Duration::from_millis(ms));
            }
            "up" => {
                c.up = Some(match value {
                    "true" | "1" | "yes" => true,
                    "false" | "0" | "no" => false,
                    _ => bail!("up={value}: not true or false"),
                })
            }
            _ => bail!("unknown setting {key:?}"),
        }
    }
    Ok(c)
}

fn apply(sim: &LinkSim, c: &Control) {
    if c.rate.is_some() || c.down_rate.is_some() {
        let now = sim.stats();
        let up = c.rate.unwrap_or(now.uplink_rate);
        let down = c.down_rate.or(c.rate).unwrap_or(now.downlink_rate);
        sim.set_rate(up, down);
    }
    if let Some(l) = c.latency {
        sim.set_latency(l);
    }
    if let Some(up) = c.up {
        sim.set_link_up(up);
    }
}

/// Applies the control file when its content differs from `last` (a missing file: nothing).
fn poll_control(sim: &LinkSim, path: &std::path::Path, last: &mut Option<String>) {
    let Ok(text) = std::fs::read_to_string(path) else {
        return;
    };
    if last.as_deref() == Some(text.as_str()) {
        return;
    }
    match parse_control(&text) {
        Ok(c) => {
            apply(sim, &c);
            eprintln!("eds-linksim: applied {}: {}", path.display(), text.trim());
        }
        Err(e) => eprintln!("eds-linksim: {}: {e:#}", path.display()),
    }
    *last = Some(text);
}

/// Whether standard input is `/dev/null` (a background job's), whose end means nothing.
fn stdin_is_null() -> bool {
    std::fs::canonicalize("/proc/self/fd/0").is_ok_and(|p| p == std::path::Path::new("/dev/null"))
}

fn print_stats(sim: &LinkSim) {
    let line = serde_json::to_string(&sim.stats()).unwrap_or_default();
    let mut out = std::io::stdout().lock();
    let _ = writeln!(out, "{line}");
    let _ = out.flush();
}

fn main() -> Result<()> {
    let a = Args::parse();
    let upstream: SocketAddr = std::net::ToSocketAddrs::to_socket_addrs(&a.upstream)
        .with_context(|| format!("--upstream {}", a.upstream))?
        .next()
        .with_context(|| format!("--upstream {} resolves to nothing", a.upstream))?;
    let config = LinkConfig {
        uplink_rate: rate(a.rate_bps),
        downlink_rate: rate(a.down_rate_bps.unwrap_or(a.rate_bps)),
        latency: Duration::from_millis(a.latency_ms),
        schedule: schedule(&a)?,
        when_down: if a.blackhole {
            DownMode::Blackhole
        } else {
            DownMode::Refuse
        },
    };
    let sim = LinkSim::start_on(a.listen.as_str(), upstream, config)
        .with_context(|| format!("listen on {}", a.listen))?;
    let mut control_text: Option<String> = None;
    if let Some(path) = &a.control {
        poll_control(&sim, path, &mut control_text);
    }
    {
        let mut out = std::io::stdout().lock();
        writeln!(out, "listening on {}", sim.addr())?;
        out.flush()?;
    }

    let (tx, stop) = mpsc::channel::<&'static str>();
    let mut signals =
        signal_hook::iterator::Signals::new([SIGTERM, SIGINT]).context("install signals")?;
    {
        let tx = tx.clone();
        std::thread::spawn(move || {
            if signals.forever().next().is_some() {
                let _ = tx.send("signal");
            }
        });
    }
    if !stdin_is_null() {
        let tx = tx.clone();
        std::thread::spawn(move || {
            let mut sink = Vec::new();
            let mut stdin = std::io::stdin().lock();
            while matches!(stdin.read_until(b'\n', &mut sink), Ok(n) if n > 0) {
                sink.clear();
            }
            let _ = tx.send("stdin closed");
        });
    }
    drop(tx);

    let tick = Duration::from_millis(100);
    let every = a
        .stats_every_s
        .map(|s| secs(s, "--stats-every-s"))
        .transpose()?;
    let mut last_stats = std::time::Instant::now();
    loop {
        match stop.recv_timeout(tick) {
            Ok(why) => {
                eprintln!("eds-linksim: {why}: stopping");
                break;
            }
            Err(mpsc::RecvTimeoutError::Disconnected) => {
                // Neither signals nor stdin can stop it now; only a signal's default action.
                std::thread::sleep(tick);
            }
            Err(mpsc::RecvTimeoutError::Timeout) => {}
        }
        if let Some(path) = &a.control {
            poll_control(&sim, path, &mut control_text);
        }
        if let Some(every) = every {
            if last_stats.elapsed() >= every {
                last_stats = std::time::Instant::now();
                print_stats(&sim);
            }
        }
    }
    print_stats(&sim);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn control_files_parse() {
        let c = parse_control("rate_bps=1000 # VDES\nlatency_ms=250\nup=false\n").unwrap();
        assert_eq!(
            c,
            Control {
                rate: Some(Some(1000)),
                down_rate: None,
                latency: Some(Duration::from_millis(250)),
                up: Some(false),
            }
        );
        let c = parse_control("rate_bps=0 down_rate_bps=none").unwrap();
        assert_eq!(c.rate, Some(None));
        assert_eq!(c.down_rate, Some(None));
        assert!(parse_control("speed=3").is_err());
        assert!(parse_control("up=maybe").is_err());
        assert_eq!(parse_control("").unwrap(), Control::default());
    }
}
