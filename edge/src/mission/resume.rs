//! What the ledger already holds of a mission: read back on every start, so a mission killed
//! at any point, or paused and resumed, continues where its records end. The ledger is the
//! only truth: a sweep is done when its `sweep` record is there (refused or inspected), an
//! anomaly is known when its `flag` record is there.

use std::collections::BTreeMap;

use eds_proto::record::{Record, RecordKind};
use serde_json::Value;

use super::track::{Anomaly, Tracker};
use crate::ledger::{Ledger, LedgerError};

/// A recorded sweep.
#[derive(Debug, Clone, PartialEq)]
pub struct DoneSweep {
    /// Index within the mission (1-based).
    pub index: u64,
    /// Whether it was inspected (or refused).
    pub inspected: bool,
    /// Points compared.
    pub points: u64,
}

/// The mission as the ledger has it.
#[derive(Debug, Clone, Default)]
pub struct Resumed {
    /// Sequence of the first `mission_start`.
    pub started: Option<u64>,
    /// Starts (1 + resumptions).
    pub starts: u64,
    /// The model hash the mission started with.
    pub model_blake3: Option<String>,
    /// Sequence of a `mission_end` with status `complete`.
    pub completed: Option<u64>,
    /// Sweeps by name.
    pub sweeps: BTreeMap<String, DoneSweep>,
    /// Anomalies from the flag records.
    pub tracker: Tracker,
    /// First and last sweep timestamps, ms.
    pub first_ms: Option<u64>,
    /// Last sweep timestamp, ms.
    pub last_ms: Option<u64>,
}

impl Resumed {
    /// The next sweep index.
    pub fn next_index(&self) -> u64 {
        self.sweeps.values().map(|s| s.index).max().unwrap_or(0) + 1
    }
}

/// Reads the records of mission `id` from `ledger`.
pub fn read(ledger: &Ledger, id: &str) -> Result<Resumed, LedgerError> {
    let mut out = Resumed::default();
    let n = ledger.len()?;
    for item in ledger.range(0..n) {
        let (seq, bytes) = item?;
        let Ok((rec, _)) = Record::decode(&bytes) else {
            continue;
        };
        let b = &rec.body;
        if !matches!(
            b.kind,
            RecordKind::MissionStart
                | RecordKind::MissionEnd
                | RecordKind::Sweep
                | RecordKind::Flag
        ) {
            continue;
        }
        let Ok(v) = serde_json::from_slice::<Value>(&b.payload) else {
            continue;
        };
        if v.get("mission").and_then(Value::as_str) != Some(id) {
            continue;
        }
        match b.kind {
            RecordKind::MissionStart => {
                out.starts += 1;
                if out.started.is_none() {
                    out.started = Some(seq);
                    out.model_blake3 = v["model"]["blake3"].as_str().map(str::to_owned);
                }
            }
            RecordKind::MissionEnd if v["status"] == "complete" => {
                out.completed = Some(seq);
            }
            RecordKind::Sweep => {
                let Some(name) = v["sweep"].as_str() else {
                    continue;
                };
                let inspected = v["status"] == "inspected";
                if inspected {
                    out.first_ms = Some(
                        out.first_ms
                            .map_or(b.timestamp_ms, |t| t.min(b.timestamp_ms)),
                    );
                    out.last_ms = Some(
                        out.last_ms
                            .map_or(b.timestamp_ms, |t| t.max(b.timestamp_ms)),
                    );
                }
                out.sweeps.insert(
                    name.to_owned(),
                    DoneSweep {
                        index: v["index"].as_u64().unwrap_or(0),
                        inspected,
                        points: v["points"].as_u64().unwrap_or(0),
                    },
                );
            }
            RecordKind::Flag => {
                let Some(id) = v["anomaly"].as_u64() else {
                    continue;
                };
                let loc = &v["location"];
                let at = [&loc["x_m"], &loc["y_m"], &loc["z_m"]].map(|c| c.as_f64().unwrap_or(0.0));
                let a = Anomaly {
                    id: id as u32,
                    element: v["element"].as_str().unwrap_or_default().to_owned(),
                    class: v["class"].as_str().unwrap_or_default().to_owned(),
                    centroid: at,
                    peak_mm: v["peak_mm"].as_f64().unwrap_or(0.0),
                    first_sweep: v["sweep"].as_str().unwrap_or_default().to_owned(),
                    flag_sequence: Some(seq),
                    sightings: 1,
                };
                let list = &mut out.tracker.anomalies;
                if !list.iter().any(|x| x.id == a.id) {
                    list.push(a);
                }
            }
            _ => {}
        }
    }
    out.tracker.anomalies.sort_by_key(|a| a.id);
    // Ids are dense (1..=n) by construction; a gap would mean a foreign record: renumber
    // defensively so `observe` keeps indexing by id.
    for (i, a) in out.tracker.anomalies.iter_mut().enumerate() {
        a.id = i as u32 + 1;
    }
    Ok(out)
}
