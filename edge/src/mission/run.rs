//! The mission loop (`eds mission run`): each sweep from the source is inspected against the
//! design prepared once, recorded as a signed `sweep` record (refused sweeps too, with the
//! reason), and every new anomaly over the flag rule is appended as a `flag` record in the
//! same group commit, ahead of its sweep — so when a sweep's record is in the ledger, so are
//! its flags, and a restart re-inspects a sweep whose record is missing without raising a flag
//! twice ([`super::resume`]). The mission ends (`END` from the source) with a `report` record
//! over the merged route and `mission_end`, or pauses (a stop request) with `mission_end`
//! status `paused`; running it again continues it.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Instant, SystemTime, UNIX_EPOCH};

use ed25519_dalek::SigningKey;
use eds_inspect::model::Model;
use eds_inspect::pipeline::{
    self, InspectConfig, Inspected, Perception, Prepared, ScanLabel, Timings,
};
use eds_inspect::report;
use eds_proto::record::{DeviceId, RecordKind, ReferenceModel};
use serde::Serialize;
use serde_json::{json, Value};

use super::merge::{self, Merged};
use super::resume::{self, DoneSweep, Resumed};
use super::source::{Next, Refusal, Sweep, SweepSource};
use super::track::{self, Anomaly, FlagRule, Sighting};
use crate::ledger::{Entry, Ledger, LedgerError};

/// A mission's settings (mission.toml, resolved).
#[derive(Debug, Clone)]
pub struct MissionConfig {
    /// Mission id: running the same id again continues the mission.
    pub id: String,
    /// Free text naming the route (tank, hull section, storey).
    pub route: String,
    /// How each sweep is inspected; `output.dir` receives the mission report.
    pub inspect: InspectConfig,
    /// The flag rule.
    pub flags: FlagRule,
    /// Attach each sweep's perception maps to its record.
    pub sweep_maps: bool,
    /// Attach every n-th sweep's cloud as it arrived (bulk, held until a link carries bulk;
    /// 0: none).
    pub sweep_clouds_every: u64,
    /// Where the merged route's per-sweep files live.
    pub state_dir: PathBuf,
    /// Device id of the records.
    pub device: DeviceId,
    /// Device key.
    pub key: SigningKey,
    /// Voxel of the merged route, metres.
    pub voxel_m: f64,
}

/// Why a mission could not run.
#[derive(Debug, thiserror::Error)]
pub enum MissionError {
    /// The ledger failed.
    #[error(transparent)]
    Ledger(#[from] LedgerError),
    /// The state folder or an output could not be written.
    #[error("{0}")]
    Io(String),
    /// The configuration does not fit the mission recorded so far.
    #[error("{0}")]
    Config(String),
}

/// What happened, for progress lines and JSON events.
#[derive(Debug, Clone, Serialize)]
#[serde(tag = "event", rename_all = "snake_case")]
pub enum Event {
    /// The mission (re)started.
    Started {
        /// Mission id.
        mission: String,
        /// Whether it continues a recorded mission.
        resumed: bool,
        /// Sweeps already recorded.
        sweeps_done: u64,
        /// Anomalies already flagged.
        anomalies: u64,
        /// Sequence of the mission_start record.
        sequence: u64,
        /// Where the sweeps come from (a stream's bound address).
        source: Value,
    },
    /// A sweep was recorded.
    Sweep {
        /// Sweep name.
        sweep: String,
        /// Index within the mission.
        index: u64,
        /// Its record's sequence.
        sequence: u64,
        /// `inspected` or `refused`.
        status: &'static str,
        /// Refusal code.
        #[serde(skip_serializing_if = "Option::is_none")]
        code: Option<&'static str>,
        /// Refusal reason.
        #[serde(skip_serializing_if = "Option::is_none")]
        reason: Option<String>,
        /// Points compared.
        points: u64,
        /// New anomalies (their flags were appended with the sweep).
        new_flags: Vec<u32>,
        /// Known anomalies seen again.
        seen_again: Vec<u32>,
        /// Inspection time, ms.
        inspect_ms: u64,
        /// Wall clock when the record was durable, ms since the epoch.
        recorded_ms: u64,
    },
    /// A flag record was appended.
    Flag {
        /// Anomaly id.
        anomaly: u32,
        /// Its record's sequence.
        sequence: u64,
        /// Class.
        class: String,
        /// Element GlobalId.
        element: String,
        /// Peak deviation, mm.
        peak_mm: f64,
        /// Sweep that raised it.
        sweep: String,
        /// Wall clock when it was durable, ms since the epoch.
        recorded_ms: u64,
    },
    /// The mission ended or paused.
    Ended(Outcome),
}

/// How a mission run ended.
#[derive(Debug, Clone, Default, Serialize)]
pub struct Outcome {
    /// Mission id.
    pub mission: String,
    /// `complete`, `paused`, or `already_complete` (nothing done).
    pub status: String,
    /// Sweeps recorded, in all runs.
    pub sweeps: u64,
    /// Of which inspected.
    pub inspected: u64,
    /// Of which refused.
    pub refused: u64,
    /// Sweeps recorded by this run.
    pub this_run: u64,
    /// The anomalies.
    pub anomalies: Vec<Anomaly>,
    /// Route coverage of the selected elements' surfaces, %.
    pub coverage_pct: Option<f64>,
    /// Elements by verdict over the whole route.
    pub verdicts: std::collections::BTreeMap<String, u64>,
    /// Sequence of the report record.
    pub report_sequence: Option<u64>,
    /// Sequence of the mission_end record.
    pub end_sequence: Option<u64>,
    /// Files of the mission report.
    pub written: Vec<PathBuf>,
    /// Sweeps whose merged points were not found (recorded before the state folder was lost).
    pub merge_missing: u64,
}

fn now_ms() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as u64)
}

/// One mission run.
pub struct Mission<'a> {
    cfg: &'a MissionConfig,
    ledger: &'a Ledger,
    prepared: &'a Prepared,
    perception: Option<&'a dyn Perception>,
    state: Resumed,
    merged: Merged,
    merge_missing: u64,
    this_run: u64,
}

impl std::fmt::Debug for Mission<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Mission")
            .field("id", &self.cfg.id)
            .field("sweeps", &self.state.sweeps.len())
            .field("merged", &self.merged.len())
            .finish_non_exhaustive()
    }
}

impl<'a> Mission<'a> {
    /// Reads what the ledger holds of the mission and the merged route of its recorded sweeps.
    pub fn open(
        cfg: &'a MissionConfig,
        ledger: &'a Ledger,
        prepared: &'a Prepared,
        perception: Option<&'a dyn Perception>,
    ) -> Result<Self, MissionError> {
        let state = resume::read(ledger, &cfg.id)?;
        let model = model_blake3(prepared);
        if let (Some(was), Some(now)) = (&state.model_blake3, &model) {
            if was != now {
                return Err(MissionError::Config(format!(
                    "mission {:?} was started against the model with BLAKE3 {was}; the configuration now names one with {now}: use a new mission id",
                    cfg.id
                )));
            }
        }
        std::fs::create_dir_all(&cfg.state_dir)
            .map_err(|e| MissionError::Io(format!("{}: {e}", cfg.state_dir.display())))?;
        let mut merged = Merged::new(cfg.voxel_m);
        let mut merge_missing = 0;
        for s in state.sweeps.values().filter(|s| s.inspected) {
            match merge::read_delta(&merge::delta_path(&cfg.state_dir, s.index)) {
                Ok(d) => merged.merge_delta(&d),
                // The state folder lost or damaged: the records stand, the merged coverage
                // lacks this sweep (reported in the outcome).
                Err(_) => merge_missing += 1,
            }
        }
        Ok(Mission {
            cfg,
            ledger,
            prepared,
            perception,
            state,
            merged,
            merge_missing,
            this_run: 0,
        })
    }

    fn entry(&self, kind: RecordKind, payload: &Value) -> Entry {
        let mut e = Entry::new(kind, self.cfg.device.clone())
            .with_payload(payload.to_string().into_bytes());
        e.sensor_serial = self.cfg.inspect.sensor_serial.clone();
        e.reference_model = self.reference_model();
        e
    }

    fn reference_model(&self) -> Option<ReferenceModel> {
        let hex_hash = model_blake3(self.prepared)?;
        let mut b = [0u8; 32];
        hex::decode_to_slice(&hex_hash, &mut b).ok()?;
        Some(ReferenceModel {
            name: self
                .cfg
                .inspect
                .ifc_path
                .as_ref()
                .and_then(|p| p.file_name())
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default(),
            blake3: b,
        })
    }

    fn append(&self, entries: Vec<Entry>) -> Result<Vec<u64>, MissionError> {
        Ok(self
            .ledger
            .append_batch(&self.cfg.key, entries)?
            .into_iter()
            .map(|a| a.sequence)
            .collect())
    }

    /// Runs until the source ends the route (complete) or `stop` is set (paused).
    pub fn run(
        mut self,
        source: &mut dyn SweepSource,
        stop: &AtomicBool,
        on: &mut dyn FnMut(&Event),
    ) -> Result<Outcome, MissionError> {
        if self.state.completed.is_some() {
            let mut o = self.totals();
            o.status = "already_complete".into();
            o.end_sequence = self.state.completed;
            on(&Event::Ended(o.clone()));
            return Ok(o);
        }
        let resumed = self.state.started.is_some();
        let start = json!({
            "mission": self.cfg.id,
            "route": self.cfg.route,
            "model": {
                "file": self.reference_model().map(|m| m.name),
                "blake3": model_blake3(self.prepared),
            },
            "source": source.describe(),
            "resumed": resumed,
            "sweeps_done": self.state.sweeps.len(),
            "flag_factor": self.cfg.flags.factor,
        });
        let seq = self.append(vec![self.entry(RecordKind::MissionStart, &start)])?[0];
        on(&Event::Started {
            mission: self.cfg.id.clone(),
            resumed,
            sweeps_done: self.state.sweeps.len() as u64,
            anomalies: self.state.tracker.anomalies.len() as u64,
            sequence: seq,
            source: source.describe(),
        });
        let complete = loop {
            if stop.load(Ordering::Relaxed) {
                break false;
            }
            let done = |n: &str| self.state.sweeps.contains_key(n);
            match source.next(&done) {
                Next::Idle => continue,
                Next::End => break true,
                Next::Refused(name, r) => {
                    let seq = self.refuse(&name, &r, 0, on)?;
                    source.recorded(&name, seq, "refused");
                }
                Next::Sweep(s) => {
                    let name = s.name.clone();
                    let (seq, status) = self.sweep(*s, on)?;
                    source.recorded(&name, seq, status);
                }
            }
        };
        if complete {
            self.finish(on)
        } else {
            let mut o = self.totals();
            o.status = "paused".into();
            let end = json!({"mission": self.cfg.id, "status": "paused", "sweeps": o.sweeps, "inspected": o.inspected, "refused": o.refused, "flags": o.anomalies.len()});
            o.end_sequence = Some(self.append(vec![self.entry(RecordKind::MissionEnd, &end)])?[0]);
            on(&Event::Ended(o.clone()));
            Ok(o)
        }
    }

    fn refuse(
        &mut self,
        name: &str,
        r: &Refusal,
        inspect_ms: u64,
        on: &mut dyn FnMut(&Event),
    ) -> Result<u64, MissionError> {
        let index = self.state.next_index();
        let payload = json!({
            "mission": self.cfg.id, "sweep": name, "index": index,
            "status": "refused", "code": r.code, "reason": r.reason,
        });
        let seq = self.append(vec![self.entry(RecordKind::Sweep, &payload)])?[0];
        self.state.sweeps.insert(
            name.to_owned(),
            DoneSweep {
                index,
                inspected: false,
                points: 0,
            },
        );
        self.this_run += 1;
        on(&Event::Sweep {
            sweep: name.to_owned(),
            index,
            sequence: seq,
            status: "refused",
            code: Some(r.code),
            reason: Some(r.reason.clone()),
            points: 0,
            new_flags: Vec::new(),
            seen_again: Vec::new(),
            inspect_ms,
            recorded_ms: now_ms(),
        });
        Ok(seq)
    }

    /// Inspects and records one sweep; its record's sequence and status.
    fn sweep(
        &mut self,
        s: Sweep,
        on: &mut dyn FnMut(&Event),
    ) -> Result<(u64, &'static str), MissionError> {
        let t = Instant::now();
        let index = self.state.next_index();
        let label = ScanLabel {
            path: PathBuf::from(&s.name),
            blake3: s.blake3.clone(),
        };
        let mut timings = Timings::default();
        let points_read = s.scan.points.len() as u64;
        let Sweep {
            name,
            timestamp_ms,
            pose,
            scan,
            blake3,
            raw,
        } = s;
        let s = Meta {
            name,
            timestamp_ms,
            pose,
            blake3,
        };
        let ins = match pipeline::inspect(
            &self.cfg.inspect,
            self.prepared,
            scan,
            &label,
            self.perception,
            &mut timings,
        ) {
            Ok(i) => i,
            Err(e) => {
                let r = Refusal::new(e.code(), format!("{}: {e}", s.name));
                let seq = self.refuse(&s.name, &r, t.elapsed().as_millis() as u64, on)?;
                return Ok((seq, "refused"));
            }
        };
        let inspect_ms = t.elapsed().as_millis() as u64;
        let rule = self.cfg.flags.clone();
        let mut new_flags = Vec::new();
        let mut seen_again = Vec::new();
        for c in track::candidates(&ins.report, &rule) {
            match self.state.tracker.observe(&c, &s.name, &rule) {
                Sighting::New(id) => new_flags.push((id, c)),
                Sighting::Again(id) => {
                    if !seen_again.contains(&id) && !new_flags.iter().any(|(n, _)| *n == id) {
                        seen_again.push(id);
                    }
                }
            }
        }
        // The merged route first (a resumed mission reads it back for every recorded sweep).
        let delta = self.merged.merge(&ins.results);
        merge::write_delta(&merge::delta_path(&self.cfg.state_dir, index), &delta)
            .map_err(|e| MissionError::Io(format!("{}: {e}", self.cfg.state_dir.display())))?;

        let mut entries = Vec::new();
        for (id, c) in &new_flags {
            let payload = json!({
                "mission": self.cfg.id, "anomaly": id, "sweep": s.name,
                "class": c.class, "deviation_mm": c.peak_mm.abs(), "peak_mm": c.peak_mm,
                "tolerance_mm": c.tolerance_mm, "element": c.element, "area_m2": c.area_m2,
                "confidence": c.confidence,
                "location": {"x_m": r3(c.centroid[0]), "y_m": r3(c.centroid[1]), "z_m": r3(c.centroid[2])},
            });
            entries.push(self.entry(RecordKind::Flag, &payload));
        }
        let mut sweep_entry = self.entry(
            RecordKind::Sweep,
            &sweep_payload(
                &self.cfg.id,
                &s,
                index,
                &ins,
                points_read,
                &new_flags,
                &seen_again,
                &timings,
            ),
        );
        if let Some((name, bytes)) =
            raw.filter(|_| index.checked_rem(self.cfg.sweep_clouds_every) == Some(0))
        {
            sweep_entry
                .blobs
                .push((name, "application/octet-stream".into(), bytes));
        }
        if self.cfg.sweep_maps {
            for (name, bytes) in &ins.extra_files {
                sweep_entry
                    .blobs
                    .push((name.clone(), media_type(name).into(), bytes.clone()));
            }
        }
        entries.push(sweep_entry);
        let seqs = self.append(entries)?;
        let recorded_ms = now_ms();
        for ((id, c), seq) in new_flags.iter().zip(&seqs) {
            self.state.tracker.anomalies[*id as usize - 1].flag_sequence = Some(*seq);
            on(&Event::Flag {
                anomaly: *id,
                sequence: *seq,
                class: c.class.clone(),
                element: c.element.clone(),
                peak_mm: c.peak_mm,
                sweep: s.name.clone(),
                recorded_ms,
            });
        }
        self.state.sweeps.insert(
            s.name.clone(),
            DoneSweep {
                index,
                inspected: true,
                points: ins.report.point_count,
            },
        );
        self.this_run += 1;
        let seq = *seqs.last().expect("the sweep record");
        on(&Event::Sweep {
            sweep: s.name,
            index,
            sequence: seq,
            status: "inspected",
            code: None,
            reason: None,
            points: ins.report.point_count,
            new_flags: new_flags.iter().map(|(id, _)| *id).collect(),
            seen_again,
            inspect_ms,
            recorded_ms,
        });
        Ok((seq, "inspected"))
    }

    fn selected(&self) -> &Model {
        static EMPTY: std::sync::OnceLock<Model> = std::sync::OnceLock::new();
        self.prepared
            .design
            .as_ref()
            .map_or_else(|| EMPTY.get_or_init(Model::default), |d| &d.selected)
    }

    fn totals(&self) -> Outcome {
        let inspected = self.state.sweeps.values().filter(|s| s.inspected).count() as u64;
        Outcome {
            mission: self.cfg.id.clone(),
            sweeps: self.state.sweeps.len() as u64,
            inspected,
            refused: self.state.sweeps.len() as u64 - inspected,
            this_run: self.this_run,
            anomalies: self.state.tracker.anomalies.clone(),
            merge_missing: self.merge_missing,
            ..Outcome::default()
        }
    }

    /// The mission report over the merged route, then `mission_end`.
    fn finish(self, on: &mut dyn FnMut(&Event)) -> Result<Outcome, MissionError> {
        let mut o = self.totals();
        o.status = "complete".into();
        let results = self.merged.results();
        let model = self.selected();
        let mut rep = report::try_build(model, &results, &self.cfg.inspect.report)
            .map_err(|e| MissionError::Config(e.to_string()))?;
        rep.metadata = Some(report::Metadata {
            timestamp: self.cfg.inspect.timestamp.clone(),
            sensor_serial: self.cfg.inspect.sensor_serial.clone(),
            ifc_file: self.reference_model().map(|m| m.name).unwrap_or_default(),
            ifc_blake3: model_blake3(self.prepared).unwrap_or_default(),
            scan_file: format!("mission {} ({} sweeps)", self.cfg.id, o.inspected),
            scan_blake3: String::new(),
            software_version: self.cfg.inspect.software_version.clone(),
            mode: "mission".into(),
        });
        for e in &rep.elements {
            *o.verdicts.entry(e.verdict.to_owned()).or_default() += 1;
        }
        o.coverage_pct = Some(rep.coverage_pct);
        let written = pipeline::write_outputs(&self.cfg.inspect, model, &results, &rep)
            .map_err(|e| MissionError::Io(e.to_string()))?;
        let summary = json!({
            "mission": self.cfg.id, "route": self.cfg.route,
            "sweeps": o.sweeps, "inspected": o.inspected, "refused": o.refused,
            "first_capture_ms": self.state.first_ms, "last_capture_ms": self.state.last_ms,
            "coverage_pct": rep.coverage_pct, "compliant_pct": rep.compliant_pct,
            "max_deviation_mm": rep.max_deviation_mm, "verdicts": o.verdicts,
            "failed": rep.elements.iter().filter(|e| e.verdict == "fail").map(|e| e.global_id.clone()).collect::<Vec<_>>(),
            "anomalies": o.anomalies,
            "merged_points": results.len(),
            "merge_missing_sweeps": self.merge_missing,
        });
        let mission_json =
            serde_json::to_vec_pretty(&summary).map_err(|e| MissionError::Io(e.to_string()))?;
        let mission_path =
            pipeline::write_atomic(&self.cfg.inspect.output.dir, "mission.json", &mission_json)
                .map_err(|e| MissionError::Io(e.to_string()))?;
        let mut written = written;
        written.push(mission_path);
        let mut rec = self.entry(RecordKind::Report, &summary);
        for p in &written {
            let name = p
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default();
            let bytes =
                std::fs::read(p).map_err(|e| MissionError::Io(format!("{}: {e}", p.display())))?;
            rec.blobs
                .push((name.clone(), media_type(&name).into(), bytes));
        }
        let end = json!({
            "mission": self.cfg.id, "status": "complete", "sweeps": o.sweeps,
            "inspected": o.inspected, "refused": o.refused, "flags": o.anomalies.len(),
            "coverage_pct": rep.coverage_pct,
        });
        // One group commit: a crash leaves the report without the end (run again: another
        // report), never an end without its report.
        let seqs = self.append(vec![rec, self.entry(RecordKind::MissionEnd, &end)])?;
        o.report_sequence = Some(seqs[0]);
        o.end_sequence = Some(seqs[1]);
        o.written = written;
        on(&Event::Ended(o.clone()));
        Ok(o)
    }
}

fn model_blake3(p: &Prepared) -> Option<String> {
    p.design
        .as_ref()
        .map(|d| d.full.file_blake3.clone())
        .filter(|h| !h.is_empty())
}

fn media_type(name: &str) -> &'static str {
    if name.ends_with(".png") {
        "image/png"
    } else if name.ends_with(".json") {
        "application/json"
    } else {
        "application/octet-stream"
    }
}

fn r3(v: f64) -> f64 {
    (v * 1000.0).round() / 1000.0
}

fn ms(s: f64) -> f64 {
    (s * 10_000.0).round() / 10.0
}

fn r2(v: f64) -> f64 {
    (v * 100.0).round() / 100.0
}

/// Clusters and detections listed in a sweep record at most (the payload limit is 64 KiB).
const MAX_LISTED: usize = 64;

/// A sweep's identity once its points went to the inspection.
struct Meta {
    name: String,
    timestamp_ms: u64,
    pose: super::source::Pose,
    blake3: String,
}

/// The `sweep` record's payload (docs/formats.md §19).
#[allow(clippy::too_many_arguments)]
fn sweep_payload(
    mission: &str,
    s: &Meta,
    index: u64,
    ins: &Inspected,
    points_read: u64,
    new_flags: &[(u32, track::Candidate)],
    seen_again: &[u32],
    timings: &Timings,
) -> Value {
    let r = &ins.report;
    let elements: Vec<Value> = r
        .elements
        .iter()
        .filter(|e| e.point_count > 0)
        .take(MAX_LISTED * 2)
        .map(|e| {
            json!({
                "id": e.global_id, "class": e.class, "verdict": e.verdict, "points": e.point_count,
                "max_mm": r2(e.abs_mm.max), "p95_mm": r2(e.abs_mm.p95), "mean_mm": r2(e.signed_mm.mean),
                "coverage_pct": r2(e.coverage_pct), "tolerance_mm": e.tolerance_mm,
            })
        })
        .collect();
    let clusters: Vec<Value> = r
        .clusters
        .iter()
        .take(MAX_LISTED)
        .map(|c| {
            json!({
                "element": c.element, "centroid": c.centroid.map(r3), "peak_mm": r2(c.peak_mm),
                "area_m2": (c.area_m2 * 1e4).round() / 1e4, "points": c.point_count,
            })
        })
        .collect();
    let detections: Vec<Value> = r
        .detections
        .iter()
        .take(MAX_LISTED)
        .map(|d| {
            json!({
                "class": d.class, "confidence": d.confidence, "position": d.position.map(|p| p.map(r3)),
                "element": d.element, "cluster": d.cluster,
            })
        })
        .collect();
    json!({
        "mission": mission, "sweep": s.name, "index": index, "status": "inspected",
        "captured_ms": s.timestamp_ms, "scan_blake3": s.blake3,
        "pose": {"position": s.pose.position.map(r3), "orientation": s.pose.orientation},
        "points": r.point_count, "points_read": points_read,
        "max_deviation_mm": r2(r.max_deviation_mm), "mean_deviation_mm": r2(r.mean_deviation_mm),
        "registration": r.registration.as_ref().map(|g| json!({"method": g.method, "rms_mm": r2(g.rms_mm), "accepted": g.accepted})),
        "elements": elements, "clusters": clusters, "detections": detections,
        "new_flags": new_flags.iter().map(|(id, _)| id).collect::<Vec<_>>(), "seen_again": seen_again,
        "warnings": r.warnings.iter().map(|w| w.code).collect::<Vec<_>>(),
        "timings_ms": {
            "registration": ms(timings.registration_s), "deviation": ms(timings.deviation_s),
            "report": ms(timings.report_s), "perception": ms(timings.perception_s),
        },
    })
}
