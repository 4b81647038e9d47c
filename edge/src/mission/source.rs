//! Where a mission's sweeps come from (the seed's FrameSource): a directory the sensor driver
//! drops sweep files into, or a framed stream on a local socket ([`super::stream`]).
//!
//! **Directory convention** (docs/formats.md §19). A sweep is a point cloud file
//! (`NAME.ply` or `NAME.pcd`, sensor frame unless its pose says otherwise) and its pose
//! sidecar `NAME.pose.json`:
//!
//! ```json
//! {"timestamp_ms": 1797206400000, "position": [x, y, z], "orientation": [qx, qy, qz, qw],
//!  "frame": "sensor"}
//! ```
//!
//! Both are written under a temporary name (a leading `.` or a `.tmp` / `.part` suffix, which
//! the source never reads) and renamed into place, the sidecar first: a rename is atomic, so
//! a half-written file is never read. Sweeps are taken in name order (zero-padded names keep
//! it the capture order) as they appear; a cloud whose sidecar has not appeared within
//! [`SIDECAR_WAIT`] is refused for its missing pose. A file named `END` ends the mission.
//! Files are never moved or deleted: which sweeps are done is the ledger's to say.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use eds_inspect::geom::V3;
use eds_inspect::pipeline::{self, ScanData};
use serde::Deserialize;

/// How long a cloud file waits for its pose sidecar before it is refused.
pub const SIDECAR_WAIT: Duration = Duration::from_secs(2);
/// How often the directory is listed while waiting for the next sweep.
pub const POLL: Duration = Duration::from_millis(50);
/// The file whose presence ends the mission.
pub const END_FILE: &str = "END";

/// A sweep's pose: where the sensor was, in the design frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    /// Sensor origin, metres.
    pub position: V3,
    /// Sensor orientation, unit quaternion `[x, y, z, w]` (sensor → design).
    pub orientation: [f64; 4],
    /// Whether the points are in the sensor frame (moved by the pose) or already in the
    /// design frame.
    pub sensor_frame: bool,
}

impl Pose {
    /// The point `p` of the sensor frame in the design frame.
    pub fn apply(&self, p: V3) -> V3 {
        if !self.sensor_frame {
            return p;
        }
        let [x, y, z, w] = self.orientation;
        // v' = v + 2w (q × v) + 2 q × (q × v)
        let q = [x, y, z];
        let c1 = cross(q, p);
        let c2 = cross(q, c1);
        [
            p[0] + 2.0 * (w * c1[0] + c2[0]) + self.position[0],
            p[1] + 2.0 * (w * c1[1] + c2[1]) + self.position[1],
            p[2] + 2.0 * (w * c1[2] + c2[2]) + self.position[2],
        ]
    }
}

fn cross(a: V3, b: V3) -> V3 {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

/// A sweep as it arrived: its name, capture time, pose and points (design frame).
#[derive(Debug)]
pub struct Sweep {
    /// Unique name within the mission (the file name, or the stream's sweep id).
    pub name: String,
    /// Capture time, ms since the Unix epoch.
    pub timestamp_ms: u64,
    /// The pose.
    pub pose: Pose,
    /// Points in the design frame, the sensor origin as the scan's station.
    pub scan: ScanData,
    /// BLAKE3 of the sweep's bytes (cloud file, or stream frame), hex.
    pub blake3: String,
    /// The sweep as it arrived (file name and bytes), for `[output] sweep_clouds_every`.
    pub raw: Option<(String, Vec<u8>)>,
}

/// Why a sweep is refused (recorded as a refused `sweep` record; the mission goes on).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Refusal {
    /// Stable code: `bad_pose`, `no_pose`, `bad_scan`, `no_points`, or an inspection error's.
    pub code: &'static str,
    /// What was wrong, naming the file and field.
    pub reason: String,
}

impl Refusal {
    pub(crate) fn new(code: &'static str, reason: impl Into<String>) -> Self {
        Refusal {
            code,
            reason: reason.into(),
        }
    }
}

/// What a source yields next.
#[derive(Debug)]
pub enum Next {
    /// A sweep to inspect.
    Sweep(Box<Sweep>),
    /// A sweep that cannot be inspected (its name and why), recorded as refused.
    Refused(String, Refusal),
    /// Nothing yet; ask again.
    Idle,
    /// The mission's route is done.
    End,
}

/// A source of sweeps. `done` says whether a sweep name is already recorded (skipped).
pub trait SweepSource: Send {
    /// The next sweep not yet done, `Idle` after waiting a little when there is none.
    fn next(&mut self, done: &dyn Fn(&str) -> bool) -> Next;
    /// The sweep's record is durable (its sequence; status `inspected` or `refused`): a
    /// stream acknowledges it to the driver.
    fn recorded(&mut self, _sweep: &str, _sequence: u64, _status: &str) {}
    /// For the mission_start record.
    fn describe(&self) -> serde_json::Value;
}

/// The pose sidecar.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PoseFile {
    /// Capture time, ms since the Unix epoch.
    pub timestamp_ms: u64,
    /// Sensor origin in the design frame, metres.
    pub position: [f64; 3],
    /// `[qx, qy, qz, qw]`; identity when absent.
    pub orientation: Option<[f64; 4]>,
    /// `sensor` (default) or `design`.
    pub frame: Option<String>,
}

impl PoseFile {
    /// Checks the pose: finite numbers, a unit quaternion (within 1 %; renormalised), a known
    /// frame. `at` names the file for the message.
    pub fn pose(&self, at: &str) -> Result<Pose, Refusal> {
        for (i, v) in self.position.iter().enumerate() {
            if !v.is_finite() {
                return Err(Refusal::new(
                    "bad_pose",
                    format!("{at}: position[{i}] is {v}: a pose needs finite coordinates"),
                ));
            }
        }
        let q = self.orientation.unwrap_or([0.0, 0.0, 0.0, 1.0]);
        if let Some((i, v)) = q.iter().enumerate().find(|(_, v)| !v.is_finite()) {
            return Err(Refusal::new(
                "bad_pose",
                format!("{at}: orientation[{i}] is {v}: a pose needs a finite quaternion"),
            ));
        }
        let n = q.iter().map(|c| c * c).sum::<f64>().sqrt();
        if !(0.99..=1.01).contains(&n) {
            return Err(Refusal::new(
                "bad_pose",
                format!("{at}: orientation has norm {n:.4}: expected a unit quaternion [qx, qy, qz, qw]"),
            ));
        }
        let sensor_frame = match self.frame.as_deref().unwrap_or("sensor") {
            "sensor" => true,
            "design" => false,
            other => {
                return Err(Refusal::new(
                    "bad_pose",
                    format!("{at}: frame = {other:?}: expected \"sensor\" or \"design\""),
                ))
            }
        };
        Ok(Pose {
            position: self.position,
            orientation: q.map(|c| c / n),
            sensor_frame,
        })
    }
}

/// Moves `points` (sensor frame) into the design frame and makes the sensor origin the scan's
/// station.
pub fn to_design_frame(scan: &mut ScanData, pose: &Pose) {
    for p in &mut scan.points {
        *p = pose.apply(*p);
    }
    scan.stations = vec![pose.position];
}

/// Sweep files in a directory, taken in name order as they appear.
#[derive(Debug)]
pub struct DirSource {
    dir: PathBuf,
    /// Cloud files seen without a sidecar, since when.
    waiting: Vec<(String, Instant)>,
}

impl DirSource {
    /// Watches `dir` (which must exist).
    pub fn new(dir: &Path) -> Result<Self, String> {
        if !dir.is_dir() {
            return Err(format!("{}: not a directory", dir.display()));
        }
        Ok(DirSource {
            dir: dir.to_owned(),
            waiting: Vec::new(),
        })
    }

    /// Cloud file names present, in order.
    fn clouds(&self) -> (BTreeSet<String>, bool) {
        let mut out = BTreeSet::new();
        let mut end = false;
        if let Ok(rd) = std::fs::read_dir(&self.dir) {
            for e in rd.flatten() {
                let name = e.file_name().to_string_lossy().into_owned();
                if name == END_FILE {
                    end = true;
                }
                if is_cloud_name(&name) {
                    out.insert(name);
                }
            }
        }
        (out, end)
    }

    fn read(&mut self, name: &str) -> Option<Next> {
        let path = self.dir.join(name);
        let stem = name.rsplit_once('.').map_or(name, |(s, _)| s);
        let side = self.dir.join(format!("{stem}.pose.json"));
        // Opening a FIFO would block the mission forever, a directory cannot be read: only
        // regular files (links followed) are sweeps.
        for (p, code) in [(&path, "bad_scan"), (&side, "bad_pose")] {
            if let Some(kind) = not_regular(p) {
                self.waiting.retain(|(n, _)| n != name);
                return Some(Next::Refused(
                    name.to_owned(),
                    Refusal::new(
                        code,
                        format!("{}: a {kind}, not a regular file", p.display()),
                    ),
                ));
            }
        }
        let text = match std::fs::read(&side) {
            Ok(t) => t,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                let since = match self.waiting.iter().find(|(n, _)| n == name) {
                    Some((_, t)) => *t,
                    None => {
                        self.waiting.push((name.to_owned(), Instant::now()));
                        return None;
                    }
                };
                if since.elapsed() < SIDECAR_WAIT {
                    return None;
                }
                self.waiting.retain(|(n, _)| n != name);
                return Some(Next::Refused(
                    name.to_owned(),
                    Refusal::new(
                        "no_pose",
                        format!(
                            "{}: no pose sidecar {} (rename it into place before the cloud)",
                            path.display(),
                            side.display()
                        ),
                    ),
                ));
            }
            Err(e) => {
                return Some(Next::Refused(
                    name.to_owned(),
                    Refusal::new("no_pose", format!("{}: {e}", side.display())),
                ))
            }
        };
        self.waiting.retain(|(n, _)| n != name);
        Some(match read_sweep_files(name, &path, &side, &text) {
            Ok(s) => Next::Sweep(Box::new(s)),
            Err(r) => Next::Refused(name.to_owned(), r),
        })
    }
}

/// What `p` is when it exists and is not a regular file (after following links).
fn not_regular(p: &Path) -> Option<&'static str> {
    let m = std::fs::metadata(p).ok()?;
    let t = m.file_type();
    if t.is_file() {
        return None;
    }
    #[cfg(unix)]
    {
        use std::os::unix::fs::FileTypeExt;
        if t.is_fifo() {
            return Some("FIFO");
        }
        if t.is_socket() {
            return Some("socket");
        }
        if t.is_block_device() || t.is_char_device() {
            return Some("device");
        }
    }
    Some(if t.is_dir() {
        "directory"
    } else {
        "special file"
    })
}

/// A name the source reads: `*.ply` / `*.pcd`, not hidden, not a temporary.
fn is_cloud_name(name: &str) -> bool {
    let lower = name.to_ascii_lowercase();
    !name.starts_with('.') && (lower.ends_with(".ply") || lower.ends_with(".pcd"))
}

/// Reads one sweep: the sidecar's pose, the cloud's points, moved into the design frame.
fn read_sweep_files(name: &str, path: &Path, side: &Path, text: &[u8]) -> Result<Sweep, Refusal> {
    let at = side.display().to_string();
    let pf: PoseFile =
        serde_json::from_slice(text).map_err(|e| Refusal::new("bad_pose", format!("{at}: {e}")))?;
    let pose = pf.pose(&at)?;
    let mut scan =
        pipeline::read_scan(path).map_err(|e| Refusal::new("bad_scan", e.to_string()))?;
    if scan.points.is_empty() {
        return Err(Refusal::new(
            "no_points",
            format!(
                "{}: no point with finite coordinates ({} NaN, {} infinite dropped)",
                path.display(),
                scan.stats.skipped_nan,
                scan.stats.skipped_infinite
            ),
        ));
    }
    let bytes = std::fs::read(path)
        .map_err(|e| Refusal::new("bad_scan", format!("{}: {e}", path.display())))?;
    let blake3 = blake3::hash(&bytes).to_hex().to_string();
    to_design_frame(&mut scan, &pose);
    Ok(Sweep {
        name: name.to_owned(),
        timestamp_ms: pf.timestamp_ms,
        pose,
        scan,
        blake3,
        raw: Some((name.to_owned(), bytes)),
    })
}

impl SweepSource for DirSource {
    fn next(&mut self, done: &dyn Fn(&str) -> bool) -> Next {
        let (clouds, end) = self.clouds();
        // Strictly in name order: a cloud waiting for its sidecar holds the ones after it.
        match clouds.iter().find(|n| !done(n)) {
            Some(name) => {
                if let Some(n) = self.read(&name.clone()) {
                    return n;
                }
            }
            None if end => return Next::End,
            None => {}
        }
        std::thread::sleep(POLL);
        Next::Idle
    }

    fn describe(&self) -> serde_json::Value {
        serde_json::json!({"kind": "directory", "dir": self.dir.display().to_string()})
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pose(q: [f64; 4]) -> Pose {
        PoseFile {
            timestamp_ms: 0,
            position: [1.0, 2.0, 3.0],
            orientation: Some(q),
            frame: None,
        }
        .pose("t")
        .unwrap()
    }

    #[test]
    fn a_pose_moves_sensor_points_into_the_design_frame() {
        let id = pose([0.0, 0.0, 0.0, 1.0]);
        assert_eq!(id.apply([1.0, 0.0, 0.0]), [2.0, 2.0, 3.0]);
        // 90° about z: x → y.
        let h = std::f64::consts::FRAC_1_SQRT_2;
        let r = pose([0.0, 0.0, h, h]).apply([1.0, 0.0, 0.0]);
        assert!(
            (r[0] - 1.0).abs() < 1e-12 && (r[1] - 3.0).abs() < 1e-12,
            "{r:?}"
        );
    }

    #[test]
    fn bad_poses_are_refused_naming_the_field() {
        let mut f = PoseFile {
            timestamp_ms: 0,
            position: [0.0, f64::NAN, 0.0],
            orientation: None,
            frame: None,
        };
        let e = f.pose("s.pose.json").unwrap_err();
        assert_eq!(e.code, "bad_pose");
        assert!(e.reason.contains("position[1]"), "{}", e.reason);
        f.position = [0.0; 3];
        f.orientation = Some([0.0, 0.0, 0.0, 2.0]);
        assert!(f.pose("s").unwrap_err().reason.contains("unit quaternion"));
        f.orientation = None;
        f.frame = Some("world".into());
        assert!(f.pose("s").unwrap_err().reason.contains("\"world\""));
    }

    #[cfg(unix)]
    #[test]
    fn a_fifo_or_a_directory_named_like_a_sweep_is_refused_not_opened() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        std::fs::create_dir(d.join("b.pcd")).unwrap();
        let st = std::process::Command::new("mkfifo")
            .arg(d.join("a.ply"))
            .status()
            .unwrap();
        assert!(st.success());
        let mut src = DirSource::new(d).unwrap();
        let mut seen = Vec::new();
        for _ in 0..2 {
            match src.next(&|n: &str| seen.iter().any(|(s, _): &(String, String)| s == n)) {
                Next::Refused(n, r) => {
                    assert_eq!(r.code, "bad_scan");
                    seen.push((n, r.reason));
                }
                other => panic!("{other:?}"),
            }
        }
        assert!(seen[0].1.contains("a FIFO, not a regular file"), "{seen:?}");
        assert!(
            seen[1].1.contains("a directory, not a regular file"),
            "{seen:?}"
        );
    }

    #[test]
    fn temporaries_and_hidden_files_are_not_sweeps() {
        assert!(is_cloud_name("sweep-0001.ply"));
        assert!(is_cloud_name("S.PCD"));
        assert!(!is_cloud_name(".sweep-0001.ply"));
        assert!(!is_cloud_name("sweep-0001.ply.tmp"));
        assert!(!is_cloud_name("sweep-0001.pose.json"));
    }
}
