//! Payload classes, in priority order.

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

/// What kind of payload a work item is. The declaration order is the priority order: a class
/// earlier in the list is always sent before a later one that the link also carries (DESIGN §5:
/// flags ≫ record headers ≫ JSON reports ≫ heatmaps ≫ bulk).
///
/// Serialized in kebab-case: `flag-frame`, `beacon`, `record-headers`, `reports`, `heatmaps`,
/// `bulk`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Class {
    /// A compact signed flag frame (`eds_proto::frames::FlagFrame`, ≤ 248 bytes), sent ahead
    /// of the chain. Alert class.
    FlagFrame,
    /// An unsigned AIS beacon (`eds_proto::frames::Beacon`, 26 bytes: device, sequence,
    /// head-hash prefix, alert code) that the full signed record authenticates later. Alert
    /// class; only AIS carries it.
    Beacon,
    /// A batch of records, in sequence order. The cloud refuses a blob whose record it does not
    /// hold, so blobs wait for their batch (see `Item::after`).
    RecordHeaders,
    /// JSON blobs (`report.json`, `points.json`).
    Reports,
    /// PNG blobs (`heatmap.png`).
    Heatmaps,
    /// Everything else (point clouds, scans).
    Bulk,
}

impl Class {
    /// Every class, highest priority first.
    pub const ALL: [Class; 6] = [
        Class::FlagFrame,
        Class::Beacon,
        Class::RecordHeaders,
        Class::Reports,
        Class::Heatmaps,
        Class::Bulk,
    ];

    /// 0 for the highest priority.
    pub fn rank(self) -> u8 {
        self as u8
    }

    /// Alert classes ([`FlagFrame`](Class::FlagFrame), [`Beacon`](Class::Beacon)) pass the
    /// daily budget and the in-flight window, and are never split.
    pub fn is_alert(self) -> bool {
        matches!(self, Class::FlagFrame | Class::Beacon)
    }

    /// Whether items of this class are sent in chunks of the link's `chunk_bytes`. Blobs are;
    /// alerts and record batches go whole (the ingest takes a record batch in one request, so
    /// the uplink sizes batches to the link instead).
    pub fn is_chunked(self) -> bool {
        matches!(self, Class::Reports | Class::Heatmaps | Class::Bulk)
    }

    /// The class of a blob from its descriptor: JSON (`application/json`, `…+json`, or a
    /// `.json` name) is [`Reports`](Class::Reports), PNG (`image/png` or `.png`) is
    /// [`Heatmaps`](Class::Heatmaps), anything else [`Bulk`](Class::Bulk). The media type is
    /// looked at first (case-insensitive, parameters such as `; charset=utf-8` ignored), the
    /// name's extension (case-insensitive) after it.
    pub fn of_blob(name: &str, media_type: &str) -> Class {
        let essence = media_type
            .split(';')
            .next()
            .unwrap_or("")
            .trim()
            .to_ascii_lowercase();
        if essence == "application/json" || essence.ends_with("+json") {
            return Class::Reports;
        }
        if essence == "image/png" {
            return Class::Heatmaps;
        }
        let ext = name
            .rsplit_once('.')
            .map(|(_, e)| e.to_ascii_lowercase())
            .unwrap_or_default();
        match ext.as_str() {
            "json" => Class::Reports,
            "png" => Class::Heatmaps,
            _ => Class::Bulk,
        }
    }

    /// The kebab-case name, as in TOML and JSON.
    pub fn as_str(self) -> &'static str {
        match self {
            Class::FlagFrame => "flag-frame",
            Class::Beacon => "beacon",
            Class::RecordHeaders => "record-headers",
            Class::Reports => "reports",
            Class::Heatmaps => "heatmaps",
            Class::Bulk => "bulk",
        }
    }
}

impl fmt::Display for Class {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// A class name that is not one of [`Class::ALL`].
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown payload class `{0}` (expected flag-frame, beacon, record-headers, reports, heatmaps or bulk)")]
pub struct UnknownClass(pub String);

impl FromStr for Class {
    type Err = UnknownClass;

    fn from_str(s: &str) -> Result<Class, UnknownClass> {
        Class::ALL
            .into_iter()
            .find(|c| c.as_str() == s)
            .ok_or_else(|| UnknownClass(s.to_owned()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn priority_order_is_the_declaration_order() {
        let mut sorted = Class::ALL;
        sorted.sort();
        assert_eq!(sorted, Class::ALL);
        assert!(Class::FlagFrame < Class::RecordHeaders);
        assert!(Class::RecordHeaders < Class::Reports);
        assert!(Class::Reports < Class::Heatmaps);
        assert!(Class::Heatmaps < Class::Bulk);
        assert_eq!(
            Class::ALL.map(Class::rank),
            [0, 1, 2, 3, 4, 5],
            "rank follows the order"
        );
    }

    #[test]
    fn alerts_and_chunking() {
        let alerts: Vec<_> = Class::ALL.into_iter().filter(|c| c.is_alert()).collect();
        assert_eq!(alerts, [Class::FlagFrame, Class::Beacon]);
        let chunked: Vec<_> = Class::ALL.into_iter().filter(|c| c.is_chunked()).collect();
        assert_eq!(chunked, [Class::Reports, Class::Heatmaps, Class::Bulk]);
    }

    #[test]
    fn blob_classification() {
        for (name, media, want) in [
            ("report.json", "application/json", Class::Reports),
            (
                "points.bin",
                "application/json; charset=utf-8",
                Class::Reports,
            ),
            ("x", "application/geo+json", Class::Reports),
            ("REPORT.JSON", "application/octet-stream", Class::Reports),
            ("heatmap.png", "image/png", Class::Heatmaps),
            ("heatmap.dat", "IMAGE/PNG", Class::Heatmaps),
            ("heatmap.PNG", "application/octet-stream", Class::Heatmaps),
            ("scan.ply", "application/octet-stream", Class::Bulk),
            ("scan.pcd", "", Class::Bulk),
            ("json", "text/plain", Class::Bulk),
            ("photo.jpg", "image/jpeg", Class::Bulk),
            // The media type wins over the name.
            ("odd.json", "image/png", Class::Heatmaps),
        ] {
            assert_eq!(Class::of_blob(name, media), want, "{name} {media}");
        }
    }

    #[test]
    fn serde_and_text_names_are_kebab_case() {
        for c in Class::ALL {
            let json = serde_json::to_string(&c).unwrap();
            assert_eq!(json, format!("\"{}\"", c.as_str()));
            assert_eq!(serde_json::from_str::<Class>(&json).unwrap(), c);
            assert_eq!(c.as_str().parse::<Class>().unwrap(), c);
            assert_eq!(c.to_string(), c.as_str());
        }
        assert_eq!(
            serde_json::to_string(&Class::FlagFrame).unwrap(),
            "\"flag-frame\""
        );
        assert_eq!(
            serde_json::to_string(&Class::RecordHeaders).unwrap(),
            "\"record-headers\""
        );
        let err = "flags".parse::<Class>().unwrap_err();
        assert!(err.to_string().contains("`flags`"));
    }
}
