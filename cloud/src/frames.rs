//! The compact uplink frames at the cloud (docs/formats.md §12, docs/api.md § Uplink frames):
//!
//! - **Flag frames** (VDES) are verified with the device's keys — the registry's, plus the keys
//!   rotation records of the stored chain introduced, with retired keys revoked for later
//!   sequences — not against the stored chain's head, which may lag far behind. A verified frame
//!   is kept as evidence and its flag event goes to the outbox under the record hash it names,
//!   the same `outbox/{record_hash}` key as the flag record's own event, so that a sink that
//!   has the flag never gets it a second time when the record arrives (the outbox's delivery
//!   markers).
//! - **Beacons** (AIS) are unauthenticated by design. They are stored as state and reported
//!   `authenticated` only once the signed record they name is stored with a hash that starts
//!   with their prefix; a stored record with another hash refuses them (`beacon_mismatch`).

use std::collections::{BTreeMap, HashMap};

use bytes::Bytes;
use eds_proto::frames::{Beacon, DeviceTag, FlagFrame, BEACON_LEN};
use eds_proto::record::Hash;
use eds_proto::DeviceId;
use eds_shared::frames::{device_tag, verify_flag_frame};
use serde::Serialize;

use crate::flags::FlagEvent;
use crate::gate::{Gate, GateError};
use crate::layout;
use crate::registry::Registry;
use crate::store::{ObjectClass, PutOutcome, StoreError};

/// Most beacons listed by one `GET …/beacons`.
pub const MAX_BEACONS_LISTED: usize = 1000;

/// The answer to a flag frame.
#[derive(Debug, Clone, Serialize, PartialEq, Eq)]
pub struct FrameOutcome {
    /// The record hash the frame names, hex.
    pub record_hash: String,
    /// The sequence it names.
    pub sequence: u64,
    /// `queued` (new: stored and its flag queued) or `duplicate` (this frame was received
    /// before, or the record it names is already stored and its flag went out with it).
    pub status: &'static str,
}

/// What happened to one beacon of an upload.
#[derive(Debug, Clone, Serialize, PartialEq, Eq)]
pub struct BeaconResult {
    /// The device its tag names.
    pub device_id: String,
    /// The record sequence it names (its 32 bits completed from the stored chain).
    pub sequence: u64,
    /// Its alert code's name.
    pub alert: &'static str,
    /// `stored`, or `duplicate` (a beacon for this sequence was stored before; the first one is
    /// kept).
    pub status: &'static str,
    /// The record it names is stored and its hash starts with the beacon's prefix.
    pub authenticated: bool,
}

/// The answer to a beacon upload.
#[derive(Debug, Clone, Serialize)]
pub struct BeaconOutcome {
    /// Per beacon, in body order.
    pub results: Vec<BeaconResult>,
}

/// A stored beacon, as listed.
#[derive(Debug, Clone, Serialize, PartialEq, Eq)]
pub struct StoredBeacon {
    /// The record sequence it names.
    pub sequence: u64,
    /// Its device tag, hex.
    pub device_tag: String,
    /// Its record hash prefix, hex.
    pub head_hash_prefix: String,
    /// Its alert code's name.
    pub alert: &'static str,
    /// Deviation magnitude in millimetres; `null` when unknown.
    pub deviation_mm: Option<u16>,
    /// Unix seconds.
    pub timestamp_s: u32,
    /// The record it names is stored and its hash starts with the prefix.
    pub authenticated: bool,
    /// The record it names is stored with a hash that does not start with the prefix: the
    /// beacon is not the device's.
    pub mismatch: bool,
}

/// The beacons of a device.
#[derive(Debug, Clone, Serialize)]
pub struct BeaconList {
    /// The device.
    pub device_id: String,
    /// Sequence order.
    pub beacons: Vec<StoredBeacon>,
}

/// How a beacon compares with the stored chain.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum BeaconCheck {
    /// The record is stored and its hash has the prefix.
    Authenticated,
    /// The record is not stored yet.
    Pending,
    /// The record is stored with another hash.
    Mismatch,
}

/// The device tag of every registered device (formats §12.2), computed once at start. A tag
/// shared by two registered devices is kept with both, and beacons with it are refused.
pub(crate) fn device_tags(registry: &Registry) -> HashMap<DeviceTag, Vec<String>> {
    let mut tags: HashMap<DeviceTag, Vec<String>> = HashMap::new();
    for device in registry.devices() {
        // Registry ids were validated when the registry was built.
        if let Ok(id) = DeviceId::new(device) {
            tags.entry(device_tag(&id))
                .or_default()
                .push(device.to_owned());
        }
    }
    for (tag, devices) in tags.iter().filter(|(_, d)| d.len() > 1) {
        tracing::warn!(tag = %hex::encode(tag), ?devices, "registered devices share a beacon device tag: their beacons are refused");
    }
    tags
}

/// The full sequence whose low 32 bits are `low`, nearest to `next` (the stored chain's next
/// sequence): `low` itself for every chain shorter than 2^31 records.
fn full_sequence(low: u32, next: u64) -> u64 {
    const WRAP: u64 = 1 << 32;
    let base = (next & !(WRAP - 1)) | u64::from(low);
    [base.checked_sub(WRAP), Some(base), base.checked_add(WRAP)]
        .into_iter()
        .flatten()
        .min_by_key(|c| c.abs_diff(next))
        .expect("base is a candidate")
}

fn check(beacon: &Beacon, sequence: u64, hashes: &[Hash]) -> BeaconCheck {
    match usize::try_from(sequence).ok().and_then(|s| hashes.get(s)) {
        None => BeaconCheck::Pending,
        Some(h) if h.starts_with(&beacon.head_hash_prefix) => BeaconCheck::Authenticated,
        Some(_) => BeaconCheck::Mismatch,
    }
}

fn uplink(code: &'static str, message: String) -> GateError {
    GateError::Uplink {
        code,
        message,
        index: None,
        sequence: None,
    }
}

impl Gate {
    /// Verifies and stores one flag frame for `device`, and queues its provisional flag event.
    pub async fn submit_flag_frame(
        &self,
        device: &str,
        body: &[u8],
    ) -> Result<FrameOutcome, GateError> {
        let result = self.flag_frame_inner(device, body).await;
        match &result {
            Ok(o) => self
                .metrics
                .inc(&format!("eds_flag_frames_total{{status=\"{}\"}}", o.status)),
            Err(e) => self.metrics.inc(&format!(
                "eds_flag_frames_rejected_total{{code=\"{}\"}}",
                e.code()
            )),
        }
        result
    }

    async fn flag_frame_inner(&self, device: &str, body: &[u8]) -> Result<FrameOutcome, GateError> {
        if !self.registry.contains(device) {
            return Err(GateError::UnknownDevice(device.to_owned()));
        }
        let (frame, _) =
            FlagFrame::decode(body).map_err(|e| uplink(e.code(), format!("flag frame: {e}")))?;
        let seq = frame.sequence;
        let refuse = |code: &'static str, message: String| GateError::Uplink {
            code,
            message,
            index: None,
            sequence: Some(seq),
        };
        if frame.device_id.as_str() != device {
            return Err(refuse(
                "device_mismatch",
                format!(
                    "the flag frame is from device {:?}, not {device:?}",
                    frame.device_id.as_str()
                ),
            ));
        }
        let (keys, stored) = self
            .with_state(device, |v| {
                let stored = usize::try_from(seq)
                    .ok()
                    .and_then(|s| v.record_hashes().get(s).copied());
                (v.trusted_keys_at(seq), stored)
            })
            .await?;
        let frame = verify_flag_frame(body, &keys)
            .map_err(|e| refuse(e.code(), format!("flag frame (sequence {seq}): {e}")))?;
        // Verified: keep it as evidence whatever follows (an equivocation included).
        let key = layout::flag_frame(device, seq, &frame.record_hash);
        let put = self
            .store
            .put_if_absent(&key, Bytes::copy_from_slice(body), ObjectClass::Evidence)
            .await?;
        let record_hash = hex::encode(frame.record_hash);
        let outcome = |status| FrameOutcome {
            record_hash: record_hash.clone(),
            sequence: seq,
            status,
        };
        match stored {
            Some(h) if h != frame.record_hash => {
                self.metrics.inc("eds_equivocations_total");
                tracing::error!(
                    alert = "equivocation",
                    %device,
                    sequence = seq,
                    stored = %hex::encode(h),
                    received = %record_hash,
                    evidence = %key,
                    "ALERT: device signed a flag frame for another record than the one stored at its sequence"
                );
                Err(refuse(
                    "equivocation",
                    format!(
                        "equivocation at sequence {seq}: stored record {}, the flag frame names {record_hash}",
                        hex::encode(h)
                    ),
                ))
            }
            // The record is stored: its own flag event went through the outbox with it.
            Some(_) => Ok(outcome("duplicate")),
            None => {
                // Enqueued again for a frame seen before: repairs a crash between the two writes.
                if let Some(outbox) = &self.outbox {
                    outbox.enqueue(&FlagEvent::from_frame(&frame)).await?;
                }
                Ok(outcome(if put == PutOutcome::Created {
                    "queued"
                } else {
                    "duplicate"
                }))
            }
        }
    }

    /// The registered device of a beacon's tag.
    fn device_of_tag(&self, index: usize, b: &Beacon) -> Result<&str, GateError> {
        let tag = hex::encode(b.device_tag);
        let refuse = |message: String| GateError::Uplink {
            code: "unknown_device_tag",
            message,
            index: Some(index),
            sequence: None,
        };
        match self.device_tags.get(&b.device_tag).map(Vec::as_slice) {
            Some([device]) => Ok(device),
            Some(devices) => Err(refuse(format!(
                "beacon #{index}: device tag {tag} is shared by the registered devices {devices:?}"
            ))),
            None => Err(refuse(format!(
                "beacon #{index}: no registered device has the device tag {tag}"
            ))),
        }
    }

    /// Checks and stores concatenated beacons (formats §12.2). The whole upload is refused,
    /// and nothing stored, when one beacon does not decode, names no registered device, or is
    /// contradicted by a stored record.
    pub async fn submit_beacons(&self, body: &[u8]) -> Result<BeaconOutcome, GateError> {
        let result = self.beacons_inner(body).await;
        match &result {
            Ok(o) => {
                for r in &o.results {
                    self.metrics
                        .inc(&format!("eds_beacons_total{{status=\"{}\"}}", r.status));
                    if r.authenticated {
                        self.metrics.inc("eds_beacons_authenticated_total");
                    }
                }
            }
            Err(e) => self.metrics.inc(&format!(
                "eds_beacons_rejected_total{{code=\"{}\"}}",
                e.code()
            )),
        }
        result
    }

    /// One unauthenticated beacon of `device` against its hourly quota.
    fn take_beacon_quota(&self, device: &str) -> bool {
        if self.beacon_quota == u32::MAX {
            return true;
        }
        let now = std::time::Instant::now();
        let mut m = self.beacon_counts.lock().unwrap_or_else(|e| e.into_inner());
        let (start, n) = m.entry(device.to_owned()).or_insert((now, 0));
        if now.duration_since(*start) >= std::time::Duration::from_secs(3600) {
            (*start, *n) = (now, 0);
        }
        if *n >= self.beacon_quota {
            return false;
        }
        *n += 1;
        true
    }

    async fn beacons_inner(&self, body: &[u8]) -> Result<BeaconOutcome, GateError> {
        let beacons =
            Beacon::decode_concatenated(body).map_err(|(index, e)| GateError::Uplink {
                code: e.code(),
                message: format!("beacon #{index}: {e} (beacons are {BEACON_LEN} bytes each)"),
                index: Some(index),
                sequence: None,
            })?;
        let mut by_device: BTreeMap<&str, Vec<usize>> = BTreeMap::new();
        for (i, b) in beacons.iter().enumerate() {
            by_device
                .entry(self.device_of_tag(i, b)?)
                .or_default()
                .push(i);
        }
        // One look at each device's stored chain.
        let mut checked: Vec<Option<(&str, u64, BeaconCheck)>> = vec![None; beacons.len()];
        for (device, indices) in &by_device {
            let verdicts = self
                .with_state(device, |v| {
                    indices
                        .iter()
                        .map(|&i| {
                            let b = &beacons[i];
                            let seq = full_sequence(b.sequence, v.next_sequence());
                            (i, seq, check(b, seq, v.record_hashes()))
                        })
                        .collect::<Vec<_>>()
                })
                .await?;
            for (i, seq, c) in verdicts {
                checked[i] = Some((device, seq, c));
            }
        }
        let checked: Vec<(&str, u64, BeaconCheck)> = checked.into_iter().flatten().collect();
        if let Some((i, (device, seq, _))) = checked
            .iter()
            .enumerate()
            .find(|(_, (_, _, c))| *c == BeaconCheck::Mismatch)
        {
            tracing::warn!(
                alert = "beacon_mismatch",
                %device,
                sequence = seq,
                prefix = %hex::encode(beacons[i].head_hash_prefix),
                "a beacon names a stored record with another hash: not sent by the device"
            );
            return Err(GateError::Uplink {
                code: "beacon_mismatch",
                message: format!(
                    "beacon #{i}: the stored record {seq} of {device:?} does not have the hash prefix {}",
                    hex::encode(beacons[i].head_hash_prefix)
                ),
                index: Some(i),
                sequence: Some(*seq),
            });
        }
        let mut results = Vec::with_capacity(beacons.len());
        for (b, (device, seq, c)) in beacons.iter().zip(checked) {
            let authenticated = c == BeaconCheck::Authenticated;
            if !authenticated && !self.take_beacon_quota(device) {
                self.metrics.inc("eds_beacons_over_quota_total");
                results.push(BeaconResult {
                    device_id: device.to_owned(),
                    sequence: seq,
                    alert: b.alert.name(),
                    status: "over_quota",
                    authenticated,
                });
                continue;
            }
            let put = self
                .store
                .put_if_absent(
                    &layout::beacon(device, seq),
                    Bytes::copy_from_slice(&b.encode()),
                    ObjectClass::State,
                )
                .await?;
            results.push(BeaconResult {
                device_id: device.to_owned(),
                sequence: seq,
                alert: b.alert.name(),
                status: if put == PutOutcome::Created {
                    "stored"
                } else {
                    "duplicate"
                },
                authenticated: c == BeaconCheck::Authenticated,
            });
        }
        Ok(BeaconOutcome { results })
    }

    /// The stored beacons of `device` naming sequences from `from` on, at most `limit` (capped
    /// at [`MAX_BEACONS_LISTED`]), each checked against the stored chain now.
    pub async fn list_beacons(
        &self,
        device: &str,
        from: u64,
        limit: usize,
    ) -> Result<BeaconList, GateError> {
        if !self.registry.contains(device) {
            return Err(GateError::UnknownDevice(device.to_owned()));
        }
        let after = from.checked_sub(1).map(|s| layout::beacon(device, s));
        let keys = self
            .store
            .list(
                &layout::beacons_prefix(device),
                after.as_deref(),
                limit.clamp(1, MAX_BEACONS_LISTED),
            )
            .await?;
        let mut stored = Vec::with_capacity(keys.len());
        for key in &keys {
            let Some(seq) = layout::record_seq(key) else {
                continue;
            };
            let Some(bytes) = self.store.get(key).await? else {
                continue;
            };
            let b = Beacon::decode(&bytes).map_err(|e| {
                GateError::Store(StoreError::Backend(format!("{key}: not a beacon: {e}")))
            })?;
            stored.push((seq, b));
        }
        let beacons = self
            .with_state(device, |v| {
                stored
                    .iter()
                    .map(|(seq, b)| {
                        let c = check(b, *seq, v.record_hashes());
                        StoredBeacon {
                            sequence: *seq,
                            device_tag: hex::encode(b.device_tag),
                            head_hash_prefix: hex::encode(b.head_hash_prefix),
                            alert: b.alert.name(),
                            deviation_mm: b.deviation_mm,
                            timestamp_s: b.timestamp_s,
                            authenticated: c == BeaconCheck::Authenticated,
                            mismatch: c == BeaconCheck::Mismatch,
                        }
                    })
                    .collect()
            })
            .await?;
        Ok(BeaconList {
            device_id: device.to_owned(),
            beacons,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sequences_complete_to_the_nearest_of_the_stored_chain() {
        assert_eq!(full_sequence(7, 0), 7);
        assert_eq!(full_sequence(7, 1000), 7);
        assert_eq!(full_sequence(u32::MAX, 0), u64::from(u32::MAX));
        let next = (5 << 32) + 10;
        assert_eq!(full_sequence(3, next), (5 << 32) + 3);
        assert_eq!(full_sequence(u32::MAX, next), (5 << 32) - 1);
        assert_eq!(full_sequence(3, (5 << 32) - 2), (5 << 32) + 3);
        assert_eq!(
            full_sequence(3, u64::MAX),
            u64::MAX - u64::from(u32::MAX) + 3
        );
    }

    #[test]
    fn beacons_are_checked_against_the_stored_hash() {
        let b = Beacon {
            device_tag: [0; 6],
            sequence: 1,
            head_hash_prefix: [0xaa; 8],
            alert: eds_proto::frames::BeaconAlert::Flag,
            deviation_mm: None,
            timestamp_s: 0,
        };
        let hashes = [[0u8; 32], [0xaa; 32]];
        assert_eq!(check(&b, 1, &hashes), BeaconCheck::Authenticated);
        assert_eq!(check(&b, 0, &hashes), BeaconCheck::Mismatch);
        assert_eq!(check(&b, 2, &hashes), BeaconCheck::Pending);
    }
}
