//! Turning the ledger into planner items: the snapshot a pass reads, record batches, alerts
//! (flag frames, AIS beacons) and blobs.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

use eds_proto::frames::BeaconAlert;
use eds_proto::record::{Hash, Record, RecordKind};
use eds_proto::stream;
use eds_shared::frames::{beacon_from_record, flag_frame_from_record, sign_flag_frame};
use eds_shared::sign::record_hash;

use super::super::planner::{Class, Item, ItemId};
use super::run::Run;
use super::work::{transient, Work};
use super::{SyncError, SyncEvent};
use crate::ledger::Ledger;
use crate::push;
use crate::push::client::BlobStatus;

/// A blob waiting to be planned.
#[derive(Debug, Clone)]
pub(super) struct BlobInfo {
    pub(super) seq: u64,
    pub(super) class: Class,
    pub(super) length: u64,
    pub(super) path: PathBuf,
}

/// The snapshot of the ledger one pass works from.
pub(super) struct Snapshot {
    pub(super) device: String,
    pub(super) len: u64,
    pub(super) receipt_size: u64,
    /// Records from `base` on.
    pub(super) base: u64,
    pub(super) records: Vec<Vec<u8>>,
}

pub(super) fn read_snapshot(ledger: &Ledger, base: u64) -> Result<Snapshot, SyncError> {
    let len = ledger.durable_len()?;
    let device = ledger
        .device_id()?
        .ok_or_else(|| SyncError::Local("the ledger is empty: nothing to sync".into()))?
        .as_str()
        .to_owned();
    let receipt_size = push::last_receipt_size(ledger, len)?;
    let base = base.min(len);
    let mut records = Vec::with_capacity((len - base) as usize);
    for item in ledger.range(base..len) {
        records.push(item?.1.to_vec());
    }
    Ok(Snapshot {
        device,
        len,
        receipt_size,
        base,
        records,
    })
}

pub(super) fn decode(bytes: &[u8], seq: u64) -> Result<Record, SyncError> {
    Record::decode(bytes)
        .map(|(r, _)| r)
        .map_err(|e| SyncError::Local(format!("ledger record {seq} does not decode: {e}")))
}

impl Run<'_> {
    /// The first look at the ledger and the cloud's head; plans what the cloud lacks. `Ok(false)`
    /// when the cloud does not answer (out of coverage: the caller tries again).
    pub(super) fn start(&mut self, events: &mut dyn FnMut(&SyncEvent)) -> Result<bool, SyncError> {
        let (device, receipt_size) = self.engine.access.with(|l| {
            let len = l.durable_len()?;
            let device = l
                .device_id()?
                .ok_or_else(|| SyncError::Local("the ledger is empty: nothing to sync".into()))?;
            Ok((device.as_str().to_owned(), push::last_receipt_size(l, len)?))
        })?;
        let head = match self.engine.probe_client.head(&device) {
            Ok(h) => h,
            Err(e) if transient(&e) => {
                self.report.failures += 1;
                events(&SyncEvent::Retry {
                    what: "the head request".into(),
                    error: e.to_string(),
                });
                self.state.waiting = Some(format!("the cloud does not answer: {e}"));
                return Ok(false);
            }
            Err(e) => {
                return Err(SyncError::Refused {
                    what: "the head request".into(),
                    source: e,
                })
            }
        };
        self.state.waiting = None;
        // Read from the last receipt (blobs since then are checked) or from the cloud's head
        // (records to send), whichever is earlier; include the head record to compare.
        let base = head.as_ref().map_or(0, |h| h.sequence).min(receipt_size);
        let snap = self.engine.access.with(|l| read_snapshot(l, base))?;
        self.device = snap.device.clone();
        self.report.device_id = snap.device.clone();
        self.state.device_id = snap.device.clone();
        self.state.url = self.engine.options.url.clone();
        self.cloud_next = match &head {
            None => 0,
            Some(h) if h.records > snap.len => {
                // Behind the cloud: a copy of an older ledger, or one rolled back and re-signed.
                // Its signed checkpoint tells the cloud which (an equivocation is refused and
                // kept there as evidence).
                let signed = self.engine.access.with(|l| Ok(l.checkpoint()?))?;
                if let Some(signed) = signed {
                    if let Err(e) = self.engine.client.post_checkpoint(&snap.device, &signed) {
                        if e.code() == Some("equivocation") {
                            return Err(SyncError::Refused {
                                what: "the ledger's checkpoint (the ledger is behind the cloud)"
                                    .into(),
                                source: e,
                            });
                        }
                    }
                }
                return Err(SyncError::Local(format!(
                    "the cloud holds {} records of {}, the ledger only {}: another ledger signs as this device",
                    h.records, snap.device, snap.len
                )));
            }
            Some(h) => {
                let ours = snap
                    .records
                    .get(h.sequence.saturating_sub(snap.base) as usize)
                    .map(|b| hex::encode(record_hash(b)));
                if ours.as_deref() == Some(h.record_hash.as_str()) {
                    h.records
                } else {
                    // The cloud holds another record there: send ours so that it answers with
                    // its equivocation refusal (and keeps the evidence).
                    h.sequence
                }
            }
        };
        self.report.cloud_records_before = self.cloud_next;
        self.report.cloud_records = self.cloud_next;
        self.receipt_size = snap.receipt_size;
        self.state.receipt_size = snap.receipt_size;
        self.planned_until = self.cloud_next;
        self.state.prune(self.cloud_next);
        events(&SyncEvent::Start {
            cloud_records: self.cloud_next,
            ledger_records: snap.len,
        });
        self.plan(&snap, true)?;
        Ok(true)
    }

    /// Reads what the ledger holds beyond what is planned and plans it.
    pub(super) fn refresh(&mut self) -> Result<(), SyncError> {
        let from = self.planned_until;
        let snap = self.engine.access.with(|l| read_snapshot(l, from))?;
        self.plan(&snap, false)
    }

    /// Adds what is new in `snap` to the planner: alerts of new flag records, record batches
    /// (sized to the link's chunk; several may be in flight, the cloud applies them in order),
    /// blobs (each after the batch holding its record).
    fn plan(&mut self, snap: &Snapshot, first: bool) -> Result<(), SyncError> {
        self.ledger_len = snap.len;
        self.report.ledger_records = snap.len;
        self.state.ledger_records = snap.len;
        let profile = self.planner.profile().clone();
        let batch_bytes = profile.chunk_bytes.clamp(1024, push::MAX_BATCH_BYTES);
        let mut seq = snap.base;
        let mut batch: Vec<(u64, Vec<u8>)> = Vec::new();
        let mut batch_size = stream::STREAM_MAGIC.len();
        let mut new_blobs: Vec<(Hash, BlobInfo)> = Vec::new();
        for bytes in &snap.records {
            let record = decode(bytes, seq)?;
            let hash = record_hash(bytes);
            let unsent = seq >= self.cloud_next;
            let new_to_plan = seq >= self.planned_until;
            if unsent && new_to_plan && record.body.kind == RecordKind::Flag {
                self.add_alerts(&record, &hash, seq);
            }
            if unsent && new_to_plan {
                if !batch.is_empty()
                    && (batch.len() >= self.engine.options.max_batch_records
                        || batch_size + 4 + bytes.len() > batch_bytes)
                {
                    self.flush_batch(&mut batch);
                    batch_size = stream::STREAM_MAGIC.len();
                }
                batch_size += 4 + bytes.len();
                batch.push((seq, bytes.clone()));
            }
            // Blobs of every record since the last receipt.
            if seq >= snap.base && (first || new_to_plan) {
                for b in &record.body.blobs {
                    if !self.blobs_known.insert(b.blake3) {
                        continue;
                    }
                    let path = self.engine.access.dir();
                    let info = BlobInfo {
                        seq,
                        class: Class::of_blob(b.name.as_str(), b.media_type.as_str()),
                        length: b.length,
                        path: crate::ledger::blobs::object_path(&path, &b.blake3),
                    };
                    if seq < self.cloud_next {
                        // The cloud holds the record: ask what it has of the blob first.
                        self.blob_waiting.insert(b.blake3, info);
                        self.probes.push((b.blake3, None, Instant::now()));
                    } else {
                        // Planned after its record's batch, which is made below.
                        new_blobs.push((b.blake3, info));
                    }
                }
            }
            seq += 1;
        }
        self.flush_batch(&mut batch);
        for (hash, info) in new_blobs {
            self.add_blob(hash, info, None);
        }
        self.planned_until = self.planned_until.max(snap.len);
        Ok(())
    }

    pub(super) fn flush_batch(&mut self, batch: &mut Vec<(u64, Vec<u8>)>) {
        if batch.is_empty() {
            return;
        }
        let mut body = Vec::new();
        stream::write_header(&mut body);
        let first = batch[0].0;
        let mut hashes = Vec::new();
        let mut ends = Vec::with_capacity(batch.len());
        for (_, bytes) in batch.iter() {
            stream::write_frame(&mut body, bytes);
            ends.push(body.len() as u64);
            hashes.push(hex::encode(record_hash(bytes)));
        }
        let id = self.new_id();
        // No dependency on the batch before: batches are pipelined (the planner never lets a
        // batch overtake an earlier one that waits for a retry, and the cloud holds a batch
        // that arrives before the one ahead of it).
        let item = Item::new(id, Class::RecordHeaders, body.len() as u64).with_order_key(first);
        self.planner.add(item).expect("fresh id");
        self.works.insert(
            id,
            Work::Records {
                first,
                hashes,
                ends: Arc::new(ends),
                stream: Arc::new(body),
            },
        );
        self.record_items.insert(first, id);
        batch.clear();
    }

    pub(super) fn add_alerts(&mut self, record: &Record, hash: &Hash, seq: u64) {
        if let Some(key) = &self.engine.options.key {
            if !self.state.flag_frames_acked.contains(&seq) {
                if let Some(frame) = flag_frame_from_record(record, hash) {
                    if let Ok(bytes) = sign_flag_frame(&frame, key) {
                        let id = self.new_id();
                        let item =
                            Item::new(id, Class::FlagFrame, bytes.len() as u64).with_order_key(seq);
                        self.planner.add(item).expect("fresh id");
                        self.works.insert(
                            id,
                            Work::Frame {
                                seq,
                                bytes: Arc::new(bytes),
                            },
                        );
                    }
                }
            }
        }
        self.unsent_flags.insert(seq, (record.clone(), *hash));
        if self.planner.profile().carries(Class::Beacon) {
            self.add_beacon(record, hash, seq);
        }
    }

    /// Queues the AIS beacon of a flag record (once).
    pub(super) fn add_beacon(&mut self, record: &Record, hash: &Hash, seq: u64) {
        if !self.state.beacons_sent.contains(&seq) && self.beacons_queued.insert(seq) {
            let beacon = beacon_from_record(record, hash, BeaconAlert::Flag)
                .encode()
                .to_vec();
            let id = self.new_id();
            let item = Item::new(id, Class::Beacon, beacon.len() as u64).with_order_key(seq);
            self.planner.add(item).expect("fresh id");
            self.works.insert(
                id,
                Work::Beacon {
                    seq,
                    bytes: Arc::new(beacon),
                },
            );
        }
    }

    pub(super) fn add_blob(&mut self, hash: Hash, info: BlobInfo, status: Option<&BlobStatus>) {
        let id = self.new_id();
        let mut item = Item::new(id, info.class, info.length).with_order_key(info.seq);
        if let Some(s) = status {
            for r in &s.received {
                item = item.with_acked(r[0], r[1] - r[0]);
            }
        }
        if info.seq >= self.cloud_next {
            if let Some((_, batch)) = self.record_items.range(..=info.seq).next_back() {
                item = item.after(*batch);
            }
        }
        self.planner.add(item).expect("fresh id");
        self.works.insert(
            id,
            Work::Blob {
                hash,
                length: info.length,
                path: info.path,
            },
        );
    }

    /// Drops alerts of records the cloud now holds: the record itself carries the flag.
    pub(super) fn drop_moot_alerts(&mut self) {
        let keep = self.unsent_flags.split_off(&self.cloud_next);
        self.unsent_flags = keep;
        let moot: Vec<ItemId> = self
            .works
            .iter()
            .filter_map(|(id, w)| match w {
                Work::Frame { seq, .. } | Work::Beacon { seq, .. } if *seq < self.cloud_next => {
                    Some(*id)
                }
                _ => None,
            })
            .collect();
        for id in moot {
            if self.planner.is_complete(id) == Some(false) {
                self.planner.remove(id);
                self.works.remove(&id);
            }
        }
    }
}
