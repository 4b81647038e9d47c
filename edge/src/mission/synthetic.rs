//! The synthetic mission (`eds mission synthetic`, alias `record`): volume for the uplink
//! tests and benchmark, not inspection (`eds mission run` is the real one). A time-compressed
//! 4-hour UC-2 mission with no connectivity, written as fast as the disk allows.
//!
//! The mission starts with a `mission_start` record and ends with `mission_end`. In between,
//! one `sweep` record every `sweep_every_s` of mission time (a small JSON payload: pose, point
//! count, max deviation), a `flag` every `flag_every_s` (payload `{"deviation_mm", "class",
//! "location": {"x_m", "y_m", "z_m"}}`, the convention the cloud and the flag frames read), and
//! `reports` evenly spread inspection reports, each a `report` record with three blobs:
//! `report.json` (a JSON report), `heatmap.png` (a PNG-signed image) and `scan.ply` (bulk).
//! Timestamps are mission time (start + offset), not wall time. Content is pseudo-random but
//! deterministic for a given seed, so two runs record the same bytes.

use std::path::Path;

use ed25519_dalek::SigningKey;
use eds_proto::record::{DeviceId, RecordKind};
use serde::Serialize;

use crate::ledger::{Entry, Ledger, LedgerError};

/// What to record.
#[derive(Debug, Clone)]
pub struct MissionSpec {
    /// Mission length in seconds of mission time.
    pub duration_s: u64,
    /// One sweep record every this many seconds.
    pub sweep_every_s: u64,
    /// One flag record every this many seconds (0: none).
    pub flag_every_s: u64,
    /// Number of inspection reports.
    pub reports: u32,
    /// Bytes of each report's `report.json`.
    pub report_json_bytes: usize,
    /// Bytes of each report's `heatmap.png`.
    pub heatmap_bytes: usize,
    /// Bytes of each report's `scan.ply`.
    pub scan_bytes: usize,
    /// Mission start, ms since the Unix epoch.
    pub start_ms: u64,
    /// Seed of the content.
    pub seed: u64,
}

impl Default for MissionSpec {
    /// The 4-hour mission of the uplink tests: 7,200 sweeps (one every 2 s), a flag every 15
    /// minutes (16), 3 reports of 40 KB JSON + 400 KB PNG + 3 MB scan each.
    fn default() -> Self {
        MissionSpec {
            duration_s: 4 * 3600,
            sweep_every_s: 2,
            flag_every_s: 15 * 60,
            reports: 3,
            report_json_bytes: 40_000,
            heatmap_bytes: 400_000,
            scan_bytes: 3_000_000,
            start_ms: 1_797_206_400_000,
            seed: 1,
        }
    }
}

/// What was recorded.
#[derive(Debug, Clone, Default, Serialize, PartialEq, Eq)]
pub struct MissionSummary {
    /// Records appended (including mission start and end).
    pub records: u64,
    /// Sequence of the first record of the mission.
    pub first_sequence: u64,
    /// Sweep records.
    pub sweeps: u64,
    /// Sequences of the flag records.
    pub flags: Vec<u64>,
    /// Sequences of the report records.
    pub reports: Vec<u64>,
    /// Blob bytes, by class: `reports` (JSON), `heatmaps` (PNG), `bulk` (scans).
    pub json_bytes: u64,
    /// PNG bytes.
    pub png_bytes: u64,
    /// Bulk bytes.
    pub bulk_bytes: u64,
    /// Bytes of the encoded records (without blobs).
    pub record_bytes: u64,
}

struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        // xorshift64*
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_f491_4f6c_dd1d)
    }

    fn bytes(&mut self, n: usize) -> Vec<u8> {
        let mut out = Vec::with_capacity(n + 8);
        while out.len() < n {
            out.extend_from_slice(&self.next().to_le_bytes());
        }
        out.truncate(n);
        out
    }

    fn unit(&mut self) -> f64 {
        (self.next() >> 11) as f64 / (1u64 << 53) as f64
    }
}

fn json_filler(rng: &mut Rng, n: usize) -> Vec<u8> {
    let mut s = String::from("{\"elements\":[");
    let mut i = 0;
    while s.len() + 80 < n {
        if i > 0 {
            s.push(',');
        }
        s.push_str(&format!(
            "{{\"id\":\"E{i:05}\",\"max_mm\":{:.2},\"mean_mm\":{:.2}}}",
            rng.unit() * 20.0,
            rng.unit() * 4.0
        ));
        i += 1;
    }
    s.push_str("]}");
    s.into_bytes()
}

/// Records the mission into the ledger at `db` (created if missing) with `key`.
pub fn record(
    db: &Path,
    key: &SigningKey,
    device: &DeviceId,
    spec: &MissionSpec,
) -> Result<MissionSummary, LedgerError> {
    let ledger = Ledger::open(db)?;
    let mut rng = Rng(spec.seed.max(1) ^ 0x9e37_79b9_7f4a_7c15);
    let mut out = MissionSummary {
        first_sequence: ledger.len()?,
        ..MissionSummary::default()
    };
    let entry = |kind: RecordKind, at_s: u64, payload: Vec<u8>| {
        let mut e = Entry::new(kind, device.clone()).with_payload(payload);
        e.sensor_serial = "LIVOX-MID360 4711".into();
        e.timestamp_ms = Some(spec.start_ms + at_s * 1000);
        e
    };
    let report_every = spec.duration_s / (u64::from(spec.reports) + 1);
    let mut pending: Vec<Entry> = vec![entry(
        RecordKind::MissionStart,
        0,
        br#"{"mission":"hull-survey","planned_s":14400}"#.to_vec(),
    )];
    let mut kinds: Vec<RecordKind> = vec![RecordKind::MissionStart];
    let sweep = spec.sweep_every_s.max(1);
    let mut t = sweep;
    let mut next_flag = if spec.flag_every_s > 0 {
        spec.flag_every_s
    } else {
        u64::MAX
    };
    let mut next_report = if spec.reports > 0 {
        report_every
    } else {
        u64::MAX
    };
    let mut reports_done = 0;
    while t <= spec.duration_s {
        pending.push(entry(
            RecordKind::Sweep,
            t,
            format!(
                "{{\"t_s\":{t},\"pose\":[{:.3},{:.3},{:.3}],\"points\":{},\"max_deviation_mm\":{:.2}}}",
                rng.unit() * 40.0,
                rng.unit() * 12.0,
                rng.unit() * 3.0,
                20_000 + rng.next() % 5000,
                rng.unit() * 8.0
            )
            .into_bytes(),
        ));
        kinds.push(RecordKind::Sweep);
        out.sweeps += 1;
        if t >= next_flag {
            let class = ["dent", "crack", "displacement", "corrosion"][(rng.next() % 4) as usize];
            let payload = serde_json::json!({
                "deviation_mm": 10.0 + (rng.unit() * 300.0).round() / 10.0,
                "class": class,
                "location": {"x_m": (rng.unit() * 4000.0).round() / 100.0, "y_m": (rng.unit() * 1200.0).round() / 100.0, "z_m": (rng.unit() * 300.0).round() / 100.0},
            });
            pending.push(entry(RecordKind::Flag, t, payload.to_string().into_bytes()));
            kinds.push(RecordKind::Flag);
            next_flag += spec.flag_every_s;
        }
        if t >= next_report && reports_done < spec.reports {
            let json = json_filler(&mut rng, spec.report_json_bytes);
            let mut png = b"\x89PNG\r\n\x1a\n".to_vec();
            png.extend(rng.bytes(spec.heatmap_bytes.saturating_sub(8)));
            let scan = rng.bytes(spec.scan_bytes);
            out.json_bytes += json.len() as u64;
            out.png_bytes += png.len() as u64;
            out.bulk_bytes += scan.len() as u64;
            let mut e = entry(
                RecordKind::Report,
                t,
                format!("{{\"report\":{reports_done}}}").into_bytes(),
            );
            e = e
                .with_blob("report.json", "application/json", json)
                .with_blob("heatmap.png", "image/png", png)
                .with_blob("scan.ply", "application/octet-stream", scan);
            pending.push(e);
            kinds.push(RecordKind::Report);
            reports_done += 1;
            next_report += report_every;
        }
        if pending.len() >= 500 {
            flush(&ledger, key, &mut pending, &mut kinds, &mut out)?;
        }
        t += sweep;
    }
    pending.push(entry(
        RecordKind::MissionEnd,
        spec.duration_s,
        br#"{"mission":"hull-survey","status":"complete"}"#.to_vec(),
    ));
    kinds.push(RecordKind::MissionEnd);
    flush(&ledger, key, &mut pending, &mut kinds, &mut out)?;
    Ok(out)
}

fn flush(
    ledger: &Ledger,
    key: &SigningKey,
    pending: &mut Vec<Entry>,
    kinds: &mut Vec<RecordKind>,
    out: &mut MissionSummary,
) -> Result<(), LedgerError> {
    if pending.is_empty() {
        return Ok(());
    }
    let appended = ledger.append_batch(key, std::mem::take(pending))?;
    for (a, kind) in appended.iter().zip(kinds.drain(..)) {
        out.records += 1;
        match kind {
            RecordKind::Flag => out.flags.push(a.sequence),
            RecordKind::Report => out.reports.push(a.sequence),
            _ => {}
        }
        if let Some(bytes) = ledger.get(a.sequence)? {
            out.record_bytes += bytes.len() as u64;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_short_mission_has_its_parts_in_order() {
        let dir = tempfile::tempdir().unwrap();
        let key = SigningKey::from_bytes(&[5; 32]);
        let spec = MissionSpec {
            duration_s: 600,
            sweep_every_s: 2,
            flag_every_s: 120,
            reports: 2,
            report_json_bytes: 1000,
            heatmap_bytes: 2000,
            scan_bytes: 5000,
            ..MissionSpec::default()
        };
        let dev = DeviceId::new("robot-m").unwrap();
        let s = record(dir.path(), &key, &dev, &spec).unwrap();
        assert_eq!(s.sweeps, 300);
        assert_eq!(s.flags.len(), 5);
        assert_eq!(s.reports.len(), 2);
        assert_eq!(s.records, 300 + 5 + 2 + 2);
        assert_eq!(s.bulk_bytes, 10_000);
        let ledger = Ledger::open_existing(dir.path()).unwrap();
        assert_eq!(ledger.len().unwrap(), s.records);
        let again = tempfile::tempdir().unwrap();
        let t = record(again.path(), &key, &dev, &spec).unwrap();
        assert_eq!(s, t, "deterministic");
    }
}
