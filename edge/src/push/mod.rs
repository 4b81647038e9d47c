//! Pushing a ledger to the cloud ingest (`eds push`): a simple, resumable and idempotent
//! uploader over the HTTP API of `eds-cloud` ([`client`]).
//!
//! One run:
//!
//! 1. asks the cloud for the device's stored head (`GET /v1/devices/{id}/head`; none yet means
//!    start at sequence 0). When the stored head is a record of this ledger, pushing resumes
//!    right after it; when it is not (the cloud holds a different record for that sequence),
//!    pushing starts *at* it, so that the cloud answers with its `equivocation` refusal and
//!    keeps the evidence;
//! 2. posts the remaining records in batches (record streams, `EDSRECS1`);
//! 3. makes sure every blob referenced by a record since the last receipt is stored: asks
//!    `GET /v1/blobs/{hash}` and uploads only the byte ranges the cloud is missing, in chunks
//!    (so a cut upload resumes where it stopped);
//! 4. posts the ledger's latest signed checkpoint and keeps the cloud's countersigned copy (the
//!    receipt) in the ledger's `receipts` tree under the tree size (u64 big-endian), flushed.
//!
//! A receipt is stored only once every record it covers, and every blob of those records, was
//! acknowledged; so the next run needs to look at blobs only from the last receipt on. Every
//! step is idempotent on the cloud's side: running `eds push` again after any failure is safe.

pub mod client;

use ed25519_dalek::VerifyingKey;

use std::collections::HashSet;

use eds_proto::checkpoint::Checkpoint;
use eds_proto::record::{Hash, Record};
use eds_proto::stream;
use eds_shared::bundle::device_origin;
use eds_shared::keys::parse_public_key;
use eds_shared::note_sig::{verify_checkpoint, verify_note, NoteVerifier};
use eds_shared::sign::{blob_hash, record_hash};
use serde::Serialize;

use crate::ledger::{Ledger, LedgerError};
use client::{Client, ClientError, Receipt};

/// Default records per batch.
pub const DEFAULT_BATCH_RECORDS: usize = 500;
/// Default blob chunk size.
pub const DEFAULT_CHUNK_BYTES: usize = 1 << 20;
/// Rounds of "ask, send what is missing" per blob before a push gives up on it.
const BLOB_ROUNDS: u32 = 4;
/// A batch is also cut before its stream would exceed this many bytes (the server's default
/// limit is 8 MiB).
pub const MAX_BATCH_BYTES: usize = 4 << 20;

/// Settings of one push.
#[derive(Debug, Clone)]
pub struct PushOptions {
    /// Records per `POST .../records` (at least 1).
    pub batch_records: usize,
    /// Bytes per blob chunk (at least 1).
    pub chunk_bytes: usize,
    /// Cloud keys a receipt must be countersigned by (empty: the key the receipt names, checked
    /// for a valid countersignature only).
    pub trusted_cloud_keys: Vec<VerifyingKey>,
}

impl Default for PushOptions {
    fn default() -> Self {
        PushOptions {
            batch_records: DEFAULT_BATCH_RECORDS,
            chunk_bytes: DEFAULT_CHUNK_BYTES,
            trusted_cloud_keys: Vec::new(),
        }
    }
}

/// The receipt a push stored.
#[derive(Debug, Clone, Default, Serialize, PartialEq, Eq)]
pub struct ReceiptSummary {
    /// Tree size it covers.
    pub size: u64,
    /// Merkle root, hex.
    pub root: String,
    /// Bytes of the countersigned checkpoint text stored.
    pub bytes: usize,
    /// The cloud's signed-note key name.
    pub cloud_name: String,
    /// The cloud's public key, hex.
    pub cloud_public_key: String,
}

/// What a push did (filled in as it goes, so a failed push still tells how far it got).
#[derive(Debug, Clone, Default, Serialize, PartialEq, Eq)]
pub struct PushSummary {
    /// Device id of the ledger.
    pub device_id: String,
    /// Server base URL.
    pub url: String,
    /// Records in the local ledger.
    pub ledger_records: u64,
    /// Records the cloud held before this push (`None`: it had none).
    pub cloud_records_before: Option<u64>,
    /// First sequence sent.
    pub start_sequence: u64,
    /// Records sent in batches.
    pub records_sent: u64,
    /// Of those, newly stored by the cloud.
    pub records_stored: u64,
    /// Of those, already stored (identical).
    pub records_duplicate: u64,
    /// Batches posted.
    pub batches: u64,
    /// Distinct blobs whose status was asked.
    pub blobs_checked: u64,
    /// Blobs the cloud already had complete.
    pub blobs_already_stored: u64,
    /// Blobs completed by this push.
    pub blobs_uploaded: u64,
    /// Chunks sent.
    pub chunks_sent: u64,
    /// Blob bytes sent.
    pub blob_bytes_sent: u64,
    /// Extra rounds of asking a blob's status (a concurrent completion by another replica, an
    /// upload the server discarded).
    pub blob_retries: u64,
    /// The receipt stored at the end.
    pub receipt: Option<ReceiptSummary>,
}

/// Progress, reported as it happens.
#[derive(Debug, Clone, PartialEq, Eq)]
#[non_exhaustive]
pub enum Progress {
    /// The cloud's head is known; records `start..ledger_records` will be sent.
    Start {
        /// Records the cloud holds (`None`: none).
        cloud_records: Option<u64>,
        /// First sequence to send.
        start: u64,
        /// Records in the ledger.
        ledger_records: u64,
    },
    /// A batch was acknowledged.
    Batch {
        /// First sequence of the batch.
        first: u64,
        /// Records in the batch.
        records: u64,
        /// Newly stored.
        stored: u64,
        /// Already stored.
        duplicates: u64,
    },
    /// A blob is complete in the cloud.
    Blob {
        /// Its BLAKE3.
        hash: Hash,
        /// Its length.
        length: u64,
        /// Bytes sent for it by this push (0: it was already stored).
        sent: u64,
    },
    /// The receipt was stored.
    Receipt(ReceiptSummary),
}

/// Why a push stopped.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum PushError {
    /// A call to the cloud failed.
    #[error("{stage}: {source}")]
    Client {
        /// What the push was doing.
        stage: &'static str,
        /// The failure.
        source: ClientError,
    },
    /// The local ledger failed.
    #[error(transparent)]
    Ledger(#[from] LedgerError),
    /// The local ledger holds something a push cannot send (empty, a blob missing).
    #[error("{0}")]
    Local(String),
    /// The cloud answered something inconsistent with what was sent (a receipt that does not
    /// verify, a batch answer for other records).
    #[error("{0}")]
    Cloud(String),
}

impl PushError {
    /// The server's refusal (4xx), when that is what stopped the push.
    pub fn refusal(&self) -> Option<&client::Refusal> {
        match self {
            PushError::Client { source, .. } => source.refusal(),
            _ => None,
        }
    }

    /// A stable code: the server's error code when it sent one, else one of
    /// `unreachable`, `server_error`, `protocol`, `invalid_url`, `tls`, `ledger`, `local`, `cloud`.
    pub fn code(&self) -> String {
        match self {
            PushError::Client { source, .. } => match (source.code(), source) {
                (Some(c), _) => c.to_owned(),
                (None, ClientError::Refused(_)) => "refused".into(),
                (None, ClientError::Server { .. }) => "server_error".into(),
                (None, ClientError::Unreachable { .. }) => "unreachable".into(),
                (None, ClientError::InvalidUrl { .. }) => "invalid_url".into(),
                (None, ClientError::Tls { .. }) => "tls".into(),
                (None, _) => "protocol".into(),
            },
            PushError::Ledger(e) => e.code().to_owned(),
            PushError::Local(_) => "local".into(),
            PushError::Cloud(_) => "cloud".into(),
        }
    }
}

fn at(stage: &'static str) -> impl Fn(ClientError) -> PushError {
    move |source| PushError::Client { stage, source }
}

/// The cloud's answer to the batch of records `first..` whose hashes (hex) are `hashes` must
/// name exactly those records, in order. A compact answer (docs/formats.md §3.1) must
/// acknowledge exactly that range, count every record once as stored or duplicate, and state
/// as stored at the batch's last sequence the hash of the last record sent: records are
/// hash-chained, so that one hash commits to every record of the batch.
pub fn check_batch_answer(
    first: u64,
    hashes: &[String],
    outcome: &client::BatchOutcome,
) -> Result<(), String> {
    if let Some(c) = &outcome.compact {
        let n = hashes.len() as u64;
        let end = first + n;
        let range = format!("the compact answer to the batch of records {first}..{end}");
        if c.first != first || c.count != n {
            return Err(format!(
                "{range} acknowledges records {}..{}",
                c.first,
                c.first.saturating_add(c.count)
            ));
        }
        if outcome.stored + outcome.duplicates != n {
            return Err(format!(
                "{range} counts {} stored and {} duplicates",
                outcome.stored, outcome.duplicates
            ));
        }
        if c.head_records < end || (outcome.stored > 0 && c.head_records != end) {
            return Err(format!(
                "{range} states a head of {} records after storing {} of them",
                c.head_records, outcome.stored
            ));
        }
        let last = hex::encode(c.last_hash);
        if !hashes.last().is_some_and(|h| h.eq_ignore_ascii_case(&last)) {
            return Err(format!(
                "{range} acknowledges record hash {last} at sequence {}, not the one sent ({})",
                end.saturating_sub(1),
                hashes.last().map_or("none", String::as_str)
            ));
        }
        return Ok(());
    }
    let ours = hashes
        .iter()
        .enumerate()
        .map(|(i, h)| (first + i as u64, h));
    let theirs = outcome.results.iter().map(|r| (r.sequence, &r.record_hash));
    if outcome.results.len() != hashes.len() || !ours.eq(theirs) {
        return Err(format!(
            "the answer to the batch of records {first}..{} names other records",
            first + hashes.len() as u64
        ));
    }
    Ok(())
}

/// The largest tree size with a stored receipt (0 when none), at most `len`.
pub fn last_receipt_size(ledger: &Ledger, len: u64) -> Result<u64, PushError> {
    let storage = |e: sled::Error| PushError::Local(format!("reading the receipts tree: {e}"));
    let mut best = 0;
    for kv in ledger.receipts().iter() {
        let (k, _) = kv.map_err(storage)?;
        if let Ok(b) = <[u8; 8]>::try_from(k.as_ref()) {
            let size = u64::from_be_bytes(b);
            if size <= len {
                best = best.max(size);
            }
        }
    }
    Ok(best)
}

/// The stored receipt for tree size `size`, if any.
pub fn stored_receipt(ledger: &Ledger, size: u64) -> Result<Option<String>, PushError> {
    let v = ledger
        .receipts()
        .get(size.to_be_bytes())
        .map_err(|e| PushError::Local(format!("reading the receipts tree: {e}")))?;
    Ok(v.map(|b| String::from_utf8_lossy(&b).into_owned()))
}

fn local_record(ledger: &Ledger, seq: u64) -> Result<Vec<u8>, PushError> {
    ledger
        .get(seq)?
        .map(|b| b.to_vec())
        .ok_or_else(|| PushError::Local(format!("the ledger has no record {seq}")))
}

/// Pushes `ledger` through `client`; `summary` is filled in as the push goes (also when it
/// fails), `progress` is told about each step.
pub fn push(
    ledger: &Ledger,
    client: &Client,
    options: &PushOptions,
    summary: &mut PushSummary,
    progress: &mut dyn FnMut(&Progress),
) -> Result<(), PushError> {
    let batch_records = options.batch_records.max(1);
    let chunk_bytes = options.chunk_bytes.max(1);
    summary.url = client.base_url().to_owned();
    // Only what is durable leaves the device: a record that a crash could still take back
    // must never reach the cloud.
    let len = ledger.durable_len()?;
    summary.ledger_records = len;
    let device = ledger
        .device_id()?
        .ok_or_else(|| PushError::Local("the ledger is empty: nothing to push".into()))?;
    let device = device.as_str();
    summary.device_id = device.to_owned();

    // 1. Where the cloud is.
    let remote = client
        .head(device)
        .map_err(at("reading the cloud's head"))?;
    summary.cloud_records_before = remote.as_ref().map(|h| h.records);
    let start = match &remote {
        None => 0,
        Some(h) if h.sequence >= len => len,
        Some(h) => {
            let ours = hex::encode(record_hash(&local_record(ledger, h.sequence)?));
            if ours == h.record_hash {
                h.sequence + 1
            } else {
                h.sequence
            }
        }
    };
    summary.start_sequence = start;
    progress(&Progress::Start {
        cloud_records: summary.cloud_records_before,
        start,
        ledger_records: len,
    });

    // 2. Records.
    let mut seq = start;
    while seq < len {
        let mut body = Vec::new();
        stream::write_header(&mut body);
        let mut hashes = Vec::new();
        for item in ledger.range(seq..len) {
            let (_, bytes) = item?;
            if !hashes.is_empty()
                && (hashes.len() >= batch_records || body.len() + 4 + bytes.len() > MAX_BATCH_BYTES)
            {
                break;
            }
            stream::write_frame(&mut body, &bytes);
            hashes.push(hex::encode(record_hash(&bytes)));
        }
        if hashes.is_empty() {
            return Err(PushError::Local(format!("the ledger has no record {seq}")));
        }
        let outcome = client
            .submit_records(device, &body)
            .map_err(at("sending records"))?;
        check_batch_answer(seq, &hashes, &outcome).map_err(PushError::Cloud)?;
        let n = hashes.len() as u64;
        summary.batches += 1;
        summary.records_sent += n;
        summary.records_stored += outcome.stored;
        summary.records_duplicate += outcome.duplicates;
        progress(&Progress::Batch {
            first: seq,
            records: n,
            stored: outcome.stored,
            duplicates: outcome.duplicates,
        });
        seq += n;
    }

    // 3. Blobs of every record since the last receipt.
    let blob_from = start.min(last_receipt_size(ledger, len)?);
    let mut wanted: Vec<(Hash, u64)> = Vec::new();
    let mut seen = HashSet::new();
    for item in ledger.range(blob_from..len) {
        let (s, bytes) = item?;
        let (record, _) = Record::decode(&bytes)
            .map_err(|e| PushError::Local(format!("record {s} does not decode: {e}")))?;
        for b in &record.body.blobs {
            if seen.insert(b.blake3) {
                wanted.push((b.blake3, b.length));
            }
        }
    }
    for (hash, length) in wanted {
        upload_blob(
            ledger,
            client,
            &hash,
            length,
            chunk_bytes,
            summary,
            progress,
        )?;
    }

    // 4. Checkpoint → receipt.
    let r = obtain_receipt(ledger, client, device, &options.trusted_cloud_keys)?;
    summary.receipt = Some(r.clone());
    progress(&Progress::Receipt(r));
    Ok(())
}

/// Submits the ledger's latest signed checkpoint, checks the cloud's countersigned copy (our
/// checkpoint, signed by the device and by the cloud key it names) and stores it in the
/// ledger's `receipts` tree under its tree size, flushed. Call it only once every record and
/// blob the checkpoint covers is acknowledged.
pub fn obtain_receipt(
    ledger: &Ledger,
    client: &Client,
    device: &str,
    trusted_cloud_keys: &[VerifyingKey],
) -> Result<ReceiptSummary, PushError> {
    obtain_receipt_within(ledger, client, device, trusted_cloud_keys, u64::MAX)?
        .ok_or_else(|| PushError::Local("the ledger has no signed checkpoint".into()))
}

/// [`obtain_receipt`] for a ledger that may grow meanwhile (the uplink beside a recorder):
/// `None` when the latest checkpoint covers more than the `held` records the cloud is known
/// to hold — records appended since the caller's snapshot; push them first.
pub fn obtain_receipt_within(
    ledger: &Ledger,
    client: &Client,
    device: &str,
    trusted_cloud_keys: &[VerifyingKey],
    held: u64,
) -> Result<Option<ReceiptSummary>, PushError> {
    let signed = ledger
        .checkpoint()?
        .ok_or_else(|| PushError::Local("the ledger has no signed checkpoint".into()))?;
    let origin = device_origin(device);
    let device_verifiers: Vec<NoteVerifier> = ledger
        .public_keys()?
        .into_iter()
        .filter_map(|k| NoteVerifier::new(origin.clone(), k).ok())
        .collect();
    let cp = verify_checkpoint(&signed, &device_verifiers).map_err(|e| {
        PushError::Local(format!(
            "the ledger's checkpoint does not verify with its keys: {e}"
        ))
    })?;
    if cp.size() > held {
        return Ok(None);
    }
    let receipt = client
        .post_checkpoint(device, &signed)
        .map_err(at("submitting the checkpoint"))?;
    check_receipt(
        &receipt,
        &cp,
        &origin,
        &device_verifiers,
        trusted_cloud_keys,
    )?;
    ledger
        .receipts()
        .insert(cp.size().to_be_bytes(), receipt.checkpoint.as_bytes())
        .map_err(|e| PushError::Local(format!("storing the receipt: {e}")))?;
    ledger
        .receipts()
        .flush()
        .map_err(|e| PushError::Local(format!("flushing the receipt: {e}")))?;
    Ok(Some(ReceiptSummary {
        size: cp.size(),
        root: hex::encode(cp.root_hash()),
        bytes: receipt.checkpoint.len(),
        cloud_name: receipt.cloud_name.clone(),
        cloud_public_key: receipt.cloud_public_key.clone(),
    }))
}

/// Makes sure the cloud stores the blob `hash`, sending only what it is missing.
fn upload_blob(
    ledger: &Ledger,
    client: &Client,
    hash: &Hash,
    length: u64,
    chunk_bytes: usize,
    summary: &mut PushSummary,
    progress: &mut dyn FnMut(&Progress),
) -> Result<(), PushError> {
    let name = hex::encode(hash);
    let mut status = client
        .blob_status(hash)
        .map_err(at("asking for a blob's status"))?;
    summary.blobs_checked += 1;
    if status.length != length {
        return Err(PushError::Cloud(format!(
            "the cloud expects blob {name} to have {} bytes, the record says {length}",
            status.length
        )));
    }
    if status.complete {
        summary.blobs_already_stored += 1;
        progress(&Progress::Blob {
            hash: *hash,
            length,
            sent: 0,
        });
        return Ok(());
    }
    let content = ledger
        .blob(hash)?
        .ok_or_else(|| PushError::Local(format!("the ledger has no content for blob {name}")))?;
    let content: &[u8] = content.as_ref();
    if content.len() as u64 != length || blob_hash(content) != *hash {
        return Err(PushError::Local(format!(
            "the ledger's content of blob {name} does not match its hash or length"
        )));
    }
    let mut sent = 0u64;
    for round in 0..BLOB_ROUNDS {
        if round > 0 {
            summary.blob_retries += 1;
            std::thread::sleep(std::time::Duration::from_millis(200 * u64::from(round)));
            status = client
                .blob_status(hash)
                .map_err(at("asking for a blob's status"))?;
            if status.complete {
                break;
            }
        }
        // Chunk uploads are open to anyone: only the server's chunks that are our bytes count
        // (a stranger's chunk for a range neither stops us from sending ours nor replaces it).
        let mut own = status.own_chunks(content);
        let mut ranges = status.missing_except(&own);
        if ranges.is_empty() && length == 0 {
            ranges = vec![(0, 0)];
        }
        match send_ranges(client, hash, content, &ranges, chunk_bytes, summary) {
            Ok((n, last, sent_chunks)) => {
                sent += n;
                own.extend(sent_chunks);
                if let Some(last) = last {
                    status = last;
                }
            }
            Err(e) => return Err(e),
        }
        if status.complete {
            break;
        }
        if length > 0 {
            // Every byte is there as our chunks, yet the blob is not complete: other chunks
            // compete with ours (or a replica stopped before joining). Ask for exactly ours.
            match client.join_blob(hash, &cover(&own, length)) {
                Ok(s) => status = s,
                // A chunk of ours vanished (a concurrent join completed the blob, or a
                // stranger's cut chunk was ours only in part): ask again.
                Err(e)
                    if matches!(
                        e.code(),
                        Some("blob_hash_mismatch" | "no_such_chunk" | "chunks_incomplete")
                    ) => {}
                Err(e) => return Err(at("joining a blob's chunks")(e)),
            }
        }
        if status.complete {
            break;
        }
    }
    if !status.complete {
        return Err(PushError::Cloud(format!(
            "blob {name} is still incomplete after {BLOB_ROUNDS} upload rounds ({} bytes missing)",
            status.missing_bytes
        )));
    }
    summary.blobs_uploaded += 1;
    progress(&Progress::Blob {
        hash: *hash,
        length,
        sent,
    });
    Ok(())
}

/// Sends `ranges` of `content` in chunks of at most `chunk_bytes`; returns the bytes sent and
/// the status after the last chunk (`None` when nothing was sent).
fn send_ranges(
    client: &Client,
    hash: &Hash,
    content: &[u8],
    ranges: &[(u64, u64)],
    chunk_bytes: usize,
    summary: &mut PushSummary,
) -> Result<(u64, Option<client::BlobStatus>, Vec<client::ChunkInfo>), PushError> {
    let mut sent = 0;
    let mut last = None;
    let mut chunks = Vec::new();
    for &(start, end) in ranges {
        let mut offset = start;
        loop {
            let stop = end.min(offset.saturating_add(chunk_bytes as u64));
            let chunk = &content[offset as usize..stop as usize];
            last = Some(
                client
                    .put_chunk(hash, offset, chunk)
                    .map_err(at("uploading a blob chunk"))?,
            );
            summary.chunks_sent += 1;
            summary.blob_bytes_sent += chunk.len() as u64;
            chunks.push(client::ChunkInfo::of(content, offset, chunk.len() as u64));
            sent += chunk.len() as u64;
            offset = stop;
            if offset >= end {
                break;
            }
        }
    }
    Ok((sent, last, chunks))
}

/// Chunks of `own` that cover `0..length`, in offset order, each reaching past the previous
/// ones (the server's join order); as far as `own` goes.
fn cover(own: &[client::ChunkInfo], length: u64) -> Vec<client::ChunkInfo> {
    let mut out: Vec<client::ChunkInfo> = Vec::new();
    let mut pos = 0;
    while pos < length {
        let Some(best) = own
            .iter()
            .filter(|c| c.offset <= pos && c.offset + c.length > pos)
            .max_by_key(|c| c.offset + c.length)
        else {
            break;
        };
        pos = best.offset + best.length;
        out.push(best.clone());
    }
    out
}

/// A receipt must be our checkpoint, signed by the device and countersigned by the key the
/// cloud names.
fn check_receipt(
    receipt: &Receipt,
    cp: &Checkpoint,
    origin: &str,
    device_verifiers: &[NoteVerifier],
    pinned: &[VerifyingKey],
) -> Result<(), PushError> {
    let bad = |why: String| PushError::Cloud(format!("the cloud's receipt is not valid: {why}"));
    let cloud_key = parse_public_key(&receipt.cloud_public_key)
        .map_err(|e| bad(format!("cloud_public_key: {e}")))?;
    if !pinned.is_empty() && !pinned.contains(&cloud_key) {
        return Err(PushError::Cloud(format!(
            "the receipt is countersigned by cloud key {}, which is not a trusted cloud key (--cloud-pubkey); not stored",
            receipt.cloud_public_key
        )));
    }
    let mut verifiers = device_verifiers.to_vec();
    verifiers.push(
        NoteVerifier::new(receipt.cloud_name.clone(), cloud_key)
            .map_err(|e| bad(format!("cloud_name {:?}: {e}", receipt.cloud_name)))?,
    );
    let note = verify_note(&receipt.checkpoint, &verifiers).map_err(|e| bad(e.to_string()))?;
    for who in [origin, receipt.cloud_name.as_str()] {
        if !note.verified_by().iter().any(|n| n == who) {
            return Err(bad(format!("it carries no valid signature of {who:?}")));
        }
    }
    let theirs = Checkpoint::parse(note.text()).map_err(|e| bad(e.to_string()))?;
    if theirs.size() != cp.size() || theirs.root_hash() != cp.root_hash() {
        return Err(bad(format!(
            "it covers {} records with another root, not our {}",
            theirs.size(),
            cp.size()
        )));
    }
    if receipt.size != cp.size() || receipt.root != hex::encode(cp.root_hash()) {
        return Err(bad("its size or root fields differ from its note".into()));
    }
    Ok(())
}
