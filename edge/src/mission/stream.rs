//! The local stream source: a robot's sensor driver pushes framed sweeps over TCP on the
//! loopback interface or a Unix socket (docs/formats.md §19.2), and reads an acknowledgement
//! line for each once its record is durable — so a driver keeps a sweep until it is
//! acknowledged and resends the unacknowledged ones after a crash of either side (a resent
//! sweep the ledger already holds is acknowledged as `duplicate`, not recorded twice).
//!
//! Frame: `EDSW` · version `1` (u8) · flags (u8; bit 0: f64 coordinates, else f32) · 2 zero
//! bytes · header length (u32 LE) · header (UTF-8 JSON: `sweep` name, `timestamp_ms`,
//! `position`, `orientation`, `frame` as in the pose sidecar, and `count` points) · `count` ×
//! 3 coordinates, little-endian. A header `{"end": true}` ends the mission. Acknowledgement:
//! one JSON line `{"sweep", "sequence", "status"}` (`inspected`, `refused`, `duplicate`).

use std::collections::HashMap;
use std::io::{BufReader, Read, Write};
use std::net::{SocketAddr, TcpListener};
use std::path::PathBuf;
use std::sync::mpsc::{self, Receiver, RecvTimeoutError, SyncSender};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use eds_inspect::geom::V3;
use eds_inspect::pipeline::ScanData;
use serde::Deserialize;

use super::source::{to_design_frame, Next, PoseFile, Refusal, Sweep, SweepSource, POLL};

/// Frame magic.
pub const MAGIC: &[u8; 4] = b"EDSW";
/// Largest header, bytes.
pub const MAX_HEADER: u32 = 64 * 1024;
/// Most points in one frame.
pub const MAX_POINTS: u64 = 20_000_000;

/// Where the stream listens.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Listen {
    /// TCP on a loopback address.
    Tcp(SocketAddr),
    /// A Unix socket path.
    Unix(PathBuf),
}

impl Listen {
    /// Parses `127.0.0.1:PORT`, `[::1]:PORT` or `unix:/path`; other interfaces are refused
    /// (the stream is for a driver on the same machine, unauthenticated).
    pub fn parse(s: &str) -> Result<Listen, String> {
        if let Some(p) = s.strip_prefix("unix:") {
            if p.is_empty() {
                return Err(format!("{s:?}: unix: needs a socket path"));
            }
            return Ok(Listen::Unix(PathBuf::from(p)));
        }
        let a: SocketAddr = s
            .parse()
            .map_err(|e| format!("{s:?}: {e} (expected 127.0.0.1:PORT or unix:/path)"))?;
        if !a.ip().is_loopback() {
            return Err(format!(
                "{s:?}: the sweep stream listens on the loopback interface only (127.0.0.1 or ::1)"
            ));
        }
        Ok(Listen::Tcp(a))
    }
}

trait Conn: Read + Write + Send {
    fn try_clone_box(&self) -> std::io::Result<Box<dyn Conn>>;
}

impl Conn for std::net::TcpStream {
    fn try_clone_box(&self) -> std::io::Result<Box<dyn Conn>> {
        Ok(Box::new(self.try_clone()?))
    }
}

#[cfg(unix)]
impl Conn for std::os::unix::net::UnixStream {
    fn try_clone_box(&self) -> std::io::Result<Box<dyn Conn>> {
        Ok(Box::new(self.try_clone()?))
    }
}

type Replier = Arc<Mutex<Box<dyn Conn>>>;

/// What a connection hands to the mission.
enum Item {
    Sweep(Box<Sweep>, Replier),
    Refused(String, Refusal, Replier),
    End,
}

/// The framing part of a header (the pose is read apart: a bad pose is a refused sweep, not
/// a broken stream).
#[derive(Debug, Deserialize)]
struct Header {
    sweep: Option<String>,
    #[serde(default)]
    end: bool,
    count: Option<u64>,
}

/// Framed sweeps on a local socket.
pub struct StreamSource {
    listen: Listen,
    bound: String,
    rx: Receiver<Item>,
    waiting: HashMap<String, Replier>,
}

impl std::fmt::Debug for StreamSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("StreamSource")
            .field("listen", &self.bound)
            .finish_non_exhaustive()
    }
}

impl StreamSource {
    /// Binds and starts accepting drivers (one thread per connection; at most 4 sweeps queued,
    /// then the drivers wait: backpressure through the socket).
    pub fn bind(listen: &Listen) -> Result<StreamSource, String> {
        let (tx, rx) = mpsc::sync_channel::<Item>(4);
        let bound = match listen {
            Listen::Tcp(a) => {
                let l = TcpListener::bind(a).map_err(|e| format!("{a}: {e}"))?;
                let local = l.local_addr().map_err(|e| e.to_string())?;
                std::thread::spawn(move || {
                    for c in l.incoming().flatten() {
                        let _ = c.set_nodelay(true);
                        spawn_conn(Box::new(c), tx.clone());
                    }
                });
                local.to_string()
            }
            #[cfg(unix)]
            Listen::Unix(p) => {
                let _ = std::fs::remove_file(p);
                let l = std::os::unix::net::UnixListener::bind(p)
                    .map_err(|e| format!("{}: {e}", p.display()))?;
                std::thread::spawn(move || {
                    for c in l.incoming().flatten() {
                        spawn_conn(Box::new(c), tx.clone());
                    }
                });
                format!("unix:{}", p.display())
            }
            #[cfg(not(unix))]
            Listen::Unix(p) => return Err(format!("{}: no Unix sockets here", p.display())),
        };
        Ok(StreamSource {
            listen: listen.clone(),
            bound,
            rx,
            waiting: HashMap::new(),
        })
    }

    /// The address actually bound (a port 0 resolved).
    pub fn bound(&self) -> &str {
        &self.bound
    }
}

fn ack(to: &Replier, sweep: &str, sequence: Option<u64>, status: &str) {
    let line = serde_json::json!({"sweep": sweep, "sequence": sequence, "status": status});
    if let Ok(mut c) = to.lock() {
        let _ = writeln!(c, "{line}");
        let _ = c.flush();
    }
}

fn spawn_conn(conn: Box<dyn Conn>, tx: SyncSender<Item>) {
    std::thread::spawn(move || {
        let Ok(w) = conn.try_clone_box() else { return };
        let reply: Replier = Arc::new(Mutex::new(w));
        let mut r = BufReader::new(conn);
        loop {
            match read_frame(&mut r) {
                Ok(None) => return,
                Ok(Some(Frame::End)) => {
                    let _ = tx.send(Item::End);
                }
                Ok(Some(Frame::Sweep(s))) => {
                    if tx.send(Item::Sweep(s, reply.clone())).is_err() {
                        return;
                    }
                }
                Ok(Some(Frame::Refused(name, why))) => {
                    if tx.send(Item::Refused(name, why, reply.clone())).is_err() {
                        return;
                    }
                }
                Err(e) => {
                    // The framing is lost: say why and close; nothing was recorded, so the
                    // driver resends.
                    let line = serde_json::json!({"error": e});
                    if let Ok(mut c) = reply.lock() {
                        let _ = writeln!(c, "{line}");
                    }
                    return;
                }
            }
        }
    });
}

enum Frame {
    Sweep(Box<Sweep>),
    Refused(String, Refusal),
    End,
}

/// Reads one frame; `Ok(None)` at a clean end of the connection, `Err` when the framing is
/// broken (bad magic, a header too long or not JSON, the connection closed inside a frame).
fn read_frame(r: &mut dyn Read) -> Result<Option<Frame>, String> {
    let mut head = [0u8; 12];
    match r.read(&mut head[..1]) {
        Ok(0) => return Ok(None),
        Ok(_) => {}
        Err(e) => return Err(format!("reading a frame: {e}")),
    }
    r.read_exact(&mut head[1..])
        .map_err(|e| format!("the connection ended inside a frame header: {e}"))?;
    if &head[..4] != MAGIC {
        return Err(format!(
            "bad frame magic {:02x?} (expected \"EDSW\")",
            &head[..4]
        ));
    }
    if head[4] != 1 {
        return Err(format!("frame version {} (this build reads 1)", head[4]));
    }
    let wide = head[5] & 1 == 1;
    let hlen = u32::from_le_bytes(head[8..12].try_into().expect("4 bytes"));
    if hlen > MAX_HEADER {
        return Err(format!("header of {hlen} bytes (at most {MAX_HEADER})"));
    }
    let mut hb = vec![0u8; hlen as usize];
    r.read_exact(&mut hb)
        .map_err(|e| format!("the connection ended inside a frame header: {e}"))?;
    let hv: serde_json::Value =
        serde_json::from_slice(&hb).map_err(|e| format!("frame header: {e}"))?;
    let h: Header = serde_json::from_value(hv.clone()).map_err(|e| format!("frame header: {e}"))?;
    if h.end {
        return Ok(Some(Frame::End));
    }
    let name = match &h.sweep {
        Some(n) if !n.is_empty() && n.len() <= 128 => n.clone(),
        _ => return Err("frame header: `sweep` (1–128 characters) is missing".into()),
    };
    let count = h
        .count
        .ok_or_else(|| format!("frame {name:?}: `count` is missing"))?;
    if count > MAX_POINTS {
        return Err(format!(
            "frame {name:?}: count {count} (at most {MAX_POINTS})"
        ));
    }
    let width = if wide { 8 } else { 4 };
    let mut body = vec![0u8; count as usize * 3 * width];
    r.read_exact(&mut body).map_err(|e| {
        format!("frame {name:?}: the connection ended inside its {count} points: {e}")
    })?;
    let hash = {
        let mut x = blake3::Hasher::new();
        x.update(&hb);
        x.update(&body);
        x.finalize().to_hex().to_string()
    };
    let at = format!("stream sweep {name:?}");
    let mut pv = hv;
    if let Some(o) = pv.as_object_mut() {
        o.remove("sweep");
        o.remove("count");
        o.remove("end");
    }
    let pose = match serde_json::from_value::<PoseFile>(pv) {
        Ok(pf) => pf.pose(&at).map(|p| (pf.timestamp_ms, p)),
        Err(e) => Err(Refusal::new("bad_pose", format!("{at}: header: {e}"))),
    };
    let (timestamp_ms, pose) = match pose {
        Ok(p) => p,
        Err(r) => return Ok(Some(Frame::Refused(name, r))),
    };
    let mut scan = ScanData::default();
    scan.points.reserve(count as usize);
    for c in body.chunks_exact(3 * width) {
        let v: V3 = if wide {
            [0, 1, 2].map(|i| f64::from_le_bytes(c[i * 8..i * 8 + 8].try_into().expect("8")))
        } else {
            [0, 1, 2].map(|i| f32::from_le_bytes(c[i * 4..i * 4 + 4].try_into().expect("4")) as f64)
        };
        if v.iter().any(|x| x.is_nan()) {
            scan.stats.skipped_nan += 1;
        } else if v.iter().any(|x| x.is_infinite()) {
            scan.stats.skipped_infinite += 1;
        } else {
            scan.points.push(v);
        }
    }
    scan.stats.points = scan.points.len() as u64;
    if scan.points.is_empty() {
        return Ok(Some(Frame::Refused(
            name,
            Refusal::new(
                "no_points",
                format!(
                    "{at}: no point with finite coordinates ({} NaN, {} infinite dropped)",
                    scan.stats.skipped_nan, scan.stats.skipped_infinite
                ),
            ),
        )));
    }
    to_design_frame(&mut scan, &pose);
    let raw_name = format!("{name}.edsw");
    Ok(Some(Frame::Sweep(Box::new(Sweep {
        name,
        timestamp_ms,
        pose,
        scan,
        blake3: hash,
        raw: Some((raw_name, {
            let mut f = encode_frame_head(&hb, wide);
            f.extend_from_slice(&body);
            f
        })),
    }))))
}

fn encode_frame_head(hb: &[u8], wide: bool) -> Vec<u8> {
    let mut out = Vec::with_capacity(12 + hb.len());
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&[1, u8::from(wide), 0, 0]);
    out.extend_from_slice(&(hb.len() as u32).to_le_bytes());
    out.extend_from_slice(hb);
    out
}

/// Encodes a sweep frame (f32 coordinates) — for drivers and the simulator.
pub fn encode_frame(header: &serde_json::Value, points: &[V3]) -> Vec<u8> {
    let hb = header.to_string().into_bytes();
    let mut out = encode_frame_head(&hb, false);
    out.reserve(points.len() * 12);
    for p in points {
        for c in p {
            out.extend_from_slice(&(*c as f32).to_le_bytes());
        }
    }
    out
}

impl SweepSource for StreamSource {
    fn next(&mut self, done: &dyn Fn(&str) -> bool) -> Next {
        match self.rx.recv_timeout(POLL) {
            Ok(Item::End) => Next::End,
            Ok(Item::Sweep(s, reply)) => {
                if done(&s.name) {
                    ack(&reply, &s.name, None, "duplicate");
                    return Next::Idle;
                }
                self.waiting.insert(s.name.clone(), reply);
                Next::Sweep(s)
            }
            Ok(Item::Refused(name, why, reply)) => {
                if done(&name) {
                    ack(&reply, &name, None, "duplicate");
                    return Next::Idle;
                }
                self.waiting.insert(name.clone(), reply);
                Next::Refused(name, why)
            }
            Err(RecvTimeoutError::Timeout) => Next::Idle,
            Err(RecvTimeoutError::Disconnected) => {
                std::thread::sleep(Duration::from_millis(50));
                Next::Idle
            }
        }
    }

    fn recorded(&mut self, sweep: &str, sequence: u64, status: &str) {
        if let Some(r) = self.waiting.remove(sweep) {
            ack(&r, sweep, Some(sequence), status);
        }
    }

    fn describe(&self) -> serde_json::Value {
        let kind = match self.listen {
            Listen::Tcp(_) => "tcp",
            Listen::Unix(_) => "unix",
        };
        serde_json::json!({"kind": kind, "listen": self.bound})
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_frame_round_trips_and_broken_frames_say_why() {
        let h = serde_json::json!({"sweep": "s1", "timestamp_ms": 5, "position": [1.0, 0.0, 0.0], "count": 2});
        let f = encode_frame(&h, &[[0.0, 0.0, 0.0], [1.0, 2.0, 3.0]]);
        match read_frame(&mut &f[..]).unwrap() {
            Some(Frame::Sweep(s)) => {
                assert_eq!(s.name, "s1");
                assert_eq!(s.scan.points, vec![[1.0, 0.0, 0.0], [2.0, 2.0, 3.0]]);
                assert_eq!(s.scan.stations, vec![[1.0, 0.0, 0.0]]);
            }
            _ => panic!("not a sweep"),
        }
        let e = read_frame(&mut &f[..f.len() - 3]).err().unwrap();
        assert!(e.contains("inside its 2 points"), "{e}");
        let mut bad = f.clone();
        bad[0] = b'X';
        assert!(read_frame(&mut &bad[..]).err().unwrap().contains("magic"));
        let nan = serde_json::json!({"sweep": "s2", "timestamp_ms": 5, "position": [1.0, 0.0, 0.0], "orientation": [0, 0, 0, 3], "count": 0});
        match read_frame(&mut &encode_frame(&nan, &[])[..]).unwrap() {
            Some(Frame::Refused(n, r)) => {
                assert_eq!(n, "s2");
                assert_eq!(r.code, "bad_pose");
            }
            _ => panic!("not refused"),
        }
        assert!(matches!(read_frame(&mut &[][..]), Ok(None)));
        assert!(Listen::parse("0.0.0.0:7700")
            .unwrap_err()
            .contains("loopback"));
        assert!(Listen::parse("127.0.0.1:0").is_ok());
        assert_eq!(
            Listen::parse("unix:/tmp/s").unwrap(),
            Listen::Unix("/tmp/s".into())
        );
    }
}
