//! The flag rule and the anomalies of a mission, tracked across sweeps.
//!
//! **Rule** (the seed's: *an anomaly over 2× its threshold is flagged at once*): a deviation
//! cluster of a sweep whose peak exceeds `factor` (2) × its element's tolerance is an
//! anomaly. A perception detection that the cluster confirms names its class
//! (`surface_void`, `rebar_exposure`, …); otherwise the class is `protrusion` or
//! `depression` by the sign of the peak. A detection alone raises no flag: its magnitude is
//! the deviation it sits on, and the built-in model's precision (MODEL_CARD) would flag clean
//! sweeps.
//!
//! **Once per anomaly**: a candidate within `radius_m` of a known anomaly's centroid on the
//! same element (or within half of it on any element: a defect seen across a corner) is that
//! anomaly seen again, not a new one. The known anomalies are rebuilt from the mission's flag
//! records when a mission resumes, so a restart raises no flag twice.

use eds_inspect::geom::V3;
use eds_inspect::report::Report;
use serde::Serialize;

/// The rule's settings (`[flags]` of mission.toml).
#[derive(Debug, Clone, PartialEq)]
pub struct FlagRule {
    /// A cluster is an anomaly when |peak| > factor × its element's tolerance.
    pub factor: f64,
    /// Sightings this close to a known anomaly are that anomaly, metres.
    pub radius_m: f64,
}

impl Default for FlagRule {
    fn default() -> Self {
        FlagRule {
            factor: 2.0,
            radius_m: 0.5,
        }
    }
}

/// An anomaly seen in one sweep.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Candidate {
    /// Element GlobalId.
    pub element: String,
    /// Flag class.
    pub class: String,
    /// Cluster centroid, design frame.
    pub centroid: V3,
    /// Signed peak deviation, mm.
    pub peak_mm: f64,
    /// The element's tolerance, mm.
    pub tolerance_mm: f64,
    /// Cluster area, m².
    pub area_m2: f64,
    /// Confidence of the confirming detection.
    pub confidence: Option<f64>,
}

/// The anomalies of one sweep's report under `rule`.
pub fn candidates(report: &Report, rule: &FlagRule) -> Vec<Candidate> {
    let mut out = Vec::new();
    for (i, c) in report.clusters.iter().enumerate() {
        let Some(gid) = &c.element else { continue };
        let Some(el) = report.elements.iter().find(|e| &e.global_id == gid) else {
            continue;
        };
        // NaN peaks are not anomalies.
        if c.peak_mm
            .abs()
            .partial_cmp(&(rule.factor * el.tolerance_mm))
            != Some(std::cmp::Ordering::Greater)
        {
            continue;
        }
        // The most confident detection this cluster confirms names the class.
        let det = report
            .detections
            .iter()
            .filter(|d| d.cluster == Some(i) && d.class.is_some())
            .max_by(|a, b| {
                a.confidence
                    .unwrap_or(0.0)
                    .total_cmp(&b.confidence.unwrap_or(0.0))
            });
        let class = match det.and_then(|d| d.class.clone()) {
            Some(c) => c,
            None if c.peak_mm > 0.0 => "protrusion".to_owned(),
            None => "depression".to_owned(),
        };
        out.push(Candidate {
            element: gid.clone(),
            class,
            centroid: c.centroid,
            peak_mm: round2(c.peak_mm),
            tolerance_mm: el.tolerance_mm,
            area_m2: (c.area_m2 * 1e4).round() / 1e4,
            confidence: det.and_then(|d| d.confidence),
        });
    }
    out
}

fn round2(v: f64) -> f64 {
    (v * 100.0).round() / 100.0
}

/// A tracked anomaly.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Anomaly {
    /// 1-based, in order of first sighting.
    pub id: u32,
    /// Element GlobalId.
    pub element: String,
    /// Class of the first sighting (the flag's).
    pub class: String,
    /// Centroid of the first sighting.
    pub centroid: V3,
    /// Largest |peak| seen, signed, mm.
    pub peak_mm: f64,
    /// Sweep that raised it.
    pub first_sweep: String,
    /// Ledger sequence of its flag record (once appended).
    pub flag_sequence: Option<u64>,
    /// Sweeps that saw it (this run; 1 for one rebuilt from the ledger).
    pub sightings: u32,
}

/// The mission's anomalies.
#[derive(Debug, Clone, Default)]
pub struct Tracker {
    /// Known anomalies, by id.
    pub anomalies: Vec<Anomaly>,
}

/// What a candidate turned out to be.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Sighting {
    /// A new anomaly (raise a flag).
    New(u32),
    /// A known one seen again.
    Again(u32),
}

impl Tracker {
    /// The known anomaly `c` is, if any.
    pub fn matching(&self, c: &Candidate, rule: &FlagRule) -> Option<u32> {
        self.anomalies
            .iter()
            .map(|a| (a, dist(a.centroid, c.centroid)))
            .filter(|(a, d)| {
                *d <= rule.radius_m && (a.element == c.element || *d <= rule.radius_m / 2.0)
            })
            .min_by(|x, y| x.1.total_cmp(&y.1))
            .map(|(a, _)| a.id)
    }

    /// Records a sighting of `c` in `sweep`.
    pub fn observe(&mut self, c: &Candidate, sweep: &str, rule: &FlagRule) -> Sighting {
        if let Some(id) = self.matching(c, rule) {
            let a = &mut self.anomalies[id as usize - 1];
            a.sightings += 1;
            if c.peak_mm.abs() > a.peak_mm.abs() {
                a.peak_mm = c.peak_mm;
            }
            return Sighting::Again(id);
        }
        let id = self.anomalies.len() as u32 + 1;
        self.anomalies.push(Anomaly {
            id,
            element: c.element.clone(),
            class: c.class.clone(),
            centroid: c.centroid,
            peak_mm: c.peak_mm,
            first_sweep: sweep.to_owned(),
            flag_sequence: None,
            sightings: 1,
        });
        Sighting::New(id)
    }
}

fn dist(a: V3, b: V3) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cand(element: &str, at: V3, peak: f64) -> Candidate {
        Candidate {
            element: element.into(),
            class: "depression".into(),
            centroid: at,
            peak_mm: peak,
            tolerance_mm: 10.0,
            area_m2: 0.1,
            confidence: None,
        }
    }

    #[test]
    fn an_anomaly_seen_by_many_sweeps_is_one_anomaly() {
        let rule = FlagRule::default();
        let mut t = Tracker::default();
        assert_eq!(
            t.observe(&cand("W1", [0.0; 3], -30.0), "s1", &rule),
            Sighting::New(1)
        );
        assert_eq!(
            t.observe(&cand("W1", [0.3, 0.0, 0.0], -35.0), "s2", &rule),
            Sighting::Again(1)
        );
        // Far away on the same wall: another anomaly.
        assert_eq!(
            t.observe(&cand("W1", [2.0, 0.0, 0.0], -30.0), "s3", &rule),
            Sighting::New(2)
        );
        // Near, but on another element and beyond half the radius: another anomaly.
        assert_eq!(
            t.observe(&cand("W2", [0.4, 0.0, 0.0], 30.0), "s4", &rule),
            Sighting::New(3)
        );
        assert_eq!(t.anomalies[0].sightings, 2);
        assert_eq!(t.anomalies[0].peak_mm, -35.0);
    }
}
