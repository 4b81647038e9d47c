//! Resumable blob uploads. A blob is accepted only when a stored, verified record references its
//! BLAKE3 (`blobrefs/{hash}`, written with the record and re-established from it), and only
//! with exactly the length and hash that record states.
//!
//! The client asks `GET /v1/blobs/{hash}` what the server has (the received byte ranges, and
//! every stored chunk with its own BLAKE3) and sends the rest as chunks
//! `PUT /v1/blobs/{hash}/chunks/{offset}`. Chunk uploads are unauthenticated, so a chunk is
//! stored under its range *and its content hash*: a second, different chunk for a range never
//! replaces or blocks the first, and nothing a stranger sends can discard a device's chunks.
//! Only the whole blob can be checked (BLAKE3 of the joined bytes against `{hash}`):
//!
//! - when the chunks cover the blob, the server joins them at once, in key order (the normal
//!   case: one uploader); a join that does not hash right discards nothing;
//! - after such a failure the client, which knows its content, recognises its own chunks in the
//!   status by their hashes, sends only what none of them covers and asks
//!   `POST /v1/blobs/{hash}/join` with the list of its chunks; the server joins exactly those.
//!
//! On completion the blob is written as evidence and every chunk of the upload is deleted. A
//! stranger's chunks therefore cost the device no resent byte, only a join request.

use bytes::Bytes;
use eds_proto::record::Hash;
use serde::{Deserialize, Serialize};

use crate::gate::{Gate, GateError};
use crate::layout;
use crate::store::ObjectClass;

/// The caps on what chunk uploads (unauthenticated writes) may hold on this replica: blobs
/// with chunks received but not complete (`limits.max_pending_uploads`), their bytes
/// (`limits.max_pending_upload_bytes`), and per blob at most twice its length (the same range
/// sent again with other bytes is stored beside the first, so a stranger could otherwise grow
/// one upload without end). An upload untouched for [`PENDING_IDLE`] stops counting.
#[derive(Debug)]
pub struct PendingUploads {
    max_uploads: usize,
    max_bytes: u64,
    pending: std::sync::Mutex<std::collections::HashMap<Hash, (u64, std::time::Instant)>>,
}

/// How long an upload that receives nothing keeps counting against the caps.
pub const PENDING_IDLE: std::time::Duration = std::time::Duration::from_secs(3600);

impl PendingUploads {
    /// Caps of `max_uploads` blobs and `max_bytes` bytes.
    pub fn new(max_uploads: usize, max_bytes: u64) -> Self {
        PendingUploads {
            max_uploads,
            max_bytes,
            pending: std::sync::Mutex::new(std::collections::HashMap::new()),
        }
    }

    /// Counts `len` more bytes for the upload of `hash` (a blob of `length` bytes), or says
    /// which cap it would exceed.
    pub fn admit(&self, hash: &Hash, length: u64, len: u64) -> Result<(), String> {
        let now = std::time::Instant::now();
        let mut p = self.pending.lock().unwrap_or_else(|e| e.into_inner());
        p.retain(|_, (_, seen)| now.duration_since(*seen) < PENDING_IDLE);
        let total: u64 = p.values().map(|(b, _)| *b).sum();
        let held = p.get(hash).map(|(b, _)| *b);
        if held.is_none() && p.len() >= self.max_uploads {
            return Err(format!(
                "{} blob uploads are pending on this server (limits.max_pending_uploads); \
                 retry later",
                p.len()
            ));
        }
        if total.saturating_add(len) > self.max_bytes {
            return Err(format!(
                "{total} bytes of chunks are pending on this server \
                 (limits.max_pending_upload_bytes); retry later"
            ));
        }
        let held = held.unwrap_or(0);
        if held.saturating_add(len) > length.saturating_mul(2).max(len) {
            return Err(format!(
                "blob {} already has {held} bytes of chunks for its {length} bytes (at most \
                 twice its length are kept): join the chunks you sent",
                hex::encode(hash)
            ));
        }
        p.insert(*hash, (held + len, now));
        Ok(())
    }

    /// The upload of `hash` is complete: it stops counting.
    pub fn complete(&self, hash: &Hash) {
        self.pending
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .remove(hash);
    }

    /// Uploads and bytes pending now.
    pub fn load(&self) -> (usize, u64) {
        let p = self.pending.lock().unwrap_or_else(|e| e.into_inner());
        (p.len(), p.values().map(|(b, _)| *b).sum())
    }
}

/// What the server holds of a blob.
#[derive(Debug, Clone, Serialize, PartialEq, Eq)]
pub struct BlobStatus {
    /// BLAKE3, hex.
    pub hash: String,
    /// Length the referencing record states.
    pub length: u64,
    /// Whether the whole blob is stored and verified.
    pub complete: bool,
    /// Byte ranges `[start, end)` received so far (empty when complete).
    pub received: Vec<[u64; 2]>,
    /// Bytes still missing.
    pub missing_bytes: u64,
    /// Every stored chunk (empty when complete), in key order. Chunks come from anyone: a
    /// client trusts only those whose hash matches its own bytes of that range.
    pub chunks: Vec<ChunkInfo>,
}

/// One stored chunk of an upload.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, Eq)]
pub struct ChunkInfo {
    /// Offset in the blob.
    pub offset: u64,
    /// Length.
    pub length: u64,
    /// BLAKE3 of the chunk's bytes, hex (`null` for a chunk stored by an earlier version).
    pub blake3: Option<String>,
}

/// Body of `POST /v1/blobs/{hash}/join`: the chunks to join, in order; each must start at or
/// before the end of the previous ones and reach past it, and together they cover the blob.
#[derive(Debug, Clone, Deserialize)]
pub struct JoinRequest {
    /// The chunks.
    pub chunks: Vec<ChunkInfo>,
}

/// A stored chunk: offset, length, content hash, key.
type Chunk = (u64, u64, Option<Hash>, String);

#[derive(Deserialize)]
struct BlobRef {
    length: u64,
}

fn blob_err(code: &'static str, message: String) -> GateError {
    GateError::Blob { code, message }
}

/// Parses a 64-digit hex BLAKE3.
pub fn parse_hash(s: &str) -> Result<Hash, GateError> {
    let mut h = [0u8; 32];
    hex::decode_to_slice(s, &mut h)
        .map_err(|_| blob_err("invalid_hash", format!("{s:?} is not 64 hex digits")))?;
    Ok(h)
}

/// Merges ranges into sorted, disjoint ranges.
fn merge(mut ranges: Vec<(u64, u64)>) -> Vec<[u64; 2]> {
    ranges.sort();
    let mut out: Vec<[u64; 2]> = Vec::new();
    for (start, end) in ranges {
        match out.last_mut() {
            Some(last) if start <= last[1] => last[1] = last[1].max(end),
            _ => out.push([start, end]),
        }
    }
    out
}

impl Gate {
    async fn blob_length(&self, hash: &Hash) -> Result<u64, GateError> {
        let mut r = self.store.get(&layout::blobref(hash)).await?;
        if r.is_none() {
            // The reference is derived from the stored record: a replica killed between the
            // record and its reference leaves it to be re-established from the record.
            self.recover_all_effects().await?;
            r = self.store.get(&layout::blobref(hash)).await?;
        }
        let Some(r) = r else {
            return Err(blob_err(
                "blob_not_referenced",
                format!(
                    "no stored record references blob {}: push its record first",
                    hex::encode(hash)
                ),
            ));
        };
        let r: BlobRef = serde_json::from_slice(&r).map_err(|e| {
            GateError::Store(crate::store::StoreError::Backend(format!("blobref: {e}")))
        })?;
        Ok(r.length)
    }

    async fn chunks(&self, hash: &Hash) -> Result<Vec<Chunk>, GateError> {
        let prefix = layout::upload_prefix(hash);
        let mut out = Vec::new();
        let mut after: Option<String> = None;
        loop {
            let keys = self.store.list(&prefix, after.as_deref(), 1000).await?;
            let Some(last) = keys.last().cloned() else {
                break;
            };
            for k in keys {
                if let Some((o, l, h)) = layout::upload_chunk_range(&k) {
                    out.push((o, l, h, k));
                }
            }
            after = Some(last);
        }
        Ok(out)
    }

    /// What the server has of a blob. A blob whose chunks cover it but that is not stored yet
    /// (the replica joining it died, or another is joining it now) is joined here.
    pub async fn blob_status(&self, hash: &Hash) -> Result<BlobStatus, GateError> {
        let length = self.blob_length(hash).await?;
        self.status_or_join(hash, length).await
    }

    fn complete_status(hash: &Hash, length: u64) -> BlobStatus {
        BlobStatus {
            hash: hex::encode(hash),
            length,
            complete: true,
            received: vec![],
            missing_bytes: 0,
            chunks: vec![],
        }
    }

    async fn status_or_join(&self, hash: &Hash, length: u64) -> Result<BlobStatus, GateError> {
        // A join that finds a chunk gone (a concurrent join finished the upload) looks again; a
        // store that keeps listing chunks it cannot read gets three tries.
        let mut attempts = 0;
        loop {
            if self.store.exists(&layout::blob(hash)).await? {
                return Ok(Self::complete_status(hash, length));
            }
            let chunks = self.chunks(hash).await?;
            let received = merge(chunks.iter().map(|(o, l, _, _)| (*o, o + l)).collect());
            let have: u64 = received.iter().map(|[s, e]| e - s).sum();
            let missing_bytes = length - have.min(length);
            attempts += 1;
            // Joined here in key order (where chunks overlap, the earlier offset's bytes, then
            // the lower content hash's): the assembly of the one uploader, normally. When it
            // does not hash right, some chunk is someone else's: nothing is discarded, and the
            // uploader names its own chunks in a join request.
            if missing_bytes == 0 && attempts <= 3 {
                let mut sorted = chunks.clone();
                sorted.sort();
                match self.join(hash, length, &sorted).await? {
                    Joined::Complete => return Ok(Self::complete_status(hash, length)),
                    Joined::ChunkGone => continue,
                    Joined::Mismatch(actual) => {
                        // Someone sent wrong bytes; nothing is discarded.
                        self.metrics.inc("eds_blob_joins_failed_total");
                        tracing::info!(
                            blob = %hex::encode(hash),
                            joined = %hex::encode(actual),
                            "the chunks of an upload do not hash to the blob; kept for a join request"
                        );
                    }
                }
            }
            return Ok(BlobStatus {
                hash: hex::encode(hash),
                length,
                complete: false,
                received,
                missing_bytes,
                chunks: chunks
                    .into_iter()
                    .map(|(offset, length, h, _)| ChunkInfo {
                        offset,
                        length,
                        blake3: h.map(hex::encode),
                    })
                    .collect(),
            });
        }
    }

    /// Joins `chunks` (sorted by offset; each reaching past the bytes joined before it, the
    /// bytes already joined taken from the earlier chunk), checks the hash and stores the blob.
    /// Never deletes a chunk unless the blob is stored.
    async fn join(&self, hash: &Hash, length: u64, chunks: &[Chunk]) -> Result<Joined, GateError> {
        let mut data = Vec::with_capacity(length as usize);
        for (o, l, _, key) in chunks {
            if o + l <= data.len() as u64 {
                continue;
            }
            if *o > data.len() as u64 {
                return Err(blob_err(
                    "chunks_incomplete",
                    format!("no chunk covers bytes {}..{o}", data.len()),
                ));
            }
            let Some(bytes) = self.store.get(key).await? else {
                return Ok(if self.store.exists(&layout::blob(hash)).await? {
                    Joined::Complete
                } else {
                    Joined::ChunkGone
                });
            };
            let skip = (data.len() as u64).saturating_sub(*o) as usize;
            data.extend_from_slice(bytes.get(skip..).unwrap_or_default());
        }
        if data.len() as u64 != length {
            return Err(blob_err(
                "chunks_incomplete",
                format!("the chunks cover {} of {length} bytes", data.len()),
            ));
        }
        let actual = eds_shared::sign::blob_hash(&data);
        if &actual != hash {
            return Ok(Joined::Mismatch(actual));
        }
        self.store_blob(hash, Bytes::from(data)).await?;
        Ok(Joined::Complete)
    }

    /// `POST /v1/blobs/{hash}/join`: joins exactly the chunks named, in order.
    pub async fn join_chunks(
        &self,
        hash: &Hash,
        req: &JoinRequest,
    ) -> Result<BlobStatus, GateError> {
        let length = self.blob_length(hash).await?;
        if self.store.exists(&layout::blob(hash)).await? {
            return Ok(Self::complete_status(hash, length));
        }
        let mut chunks: Vec<Chunk> = Vec::with_capacity(req.chunks.len());
        for c in &req.chunks {
            let h = c
                .blake3
                .as_deref()
                .map(parse_hash)
                .transpose()?
                .ok_or_else(|| blob_err("invalid_hash", "a chunk without its blake3".into()))?;
            if c.offset
                .checked_add(c.length)
                .is_none_or(|end| end > length)
            {
                return Err(blob_err(
                    "chunk_out_of_range",
                    format!(
                        "chunk [{}, +{}) is outside the blob's {length} bytes",
                        c.offset, c.length
                    ),
                ));
            }
            chunks.push((
                c.offset,
                c.length,
                Some(h),
                layout::upload_chunk(hash, c.offset, c.length, &h),
            ));
        }
        match self.join(hash, length, &chunks).await? {
            Joined::Complete => Ok(Self::complete_status(hash, length)),
            Joined::ChunkGone => {
                if self.store.exists(&layout::blob(hash)).await? {
                    return Ok(Self::complete_status(hash, length));
                }
                Err(blob_err(
                    "no_such_chunk",
                    "a chunk named is not stored: ask GET /v1/blobs/{hash} and send it".into(),
                ))
            }
            Joined::Mismatch(actual) => {
                self.metrics.inc("eds_blob_joins_failed_total");
                Err(blob_err(
                    "blob_hash_mismatch",
                    format!(
                        "the chunks named hash to {}, not {}; nothing was discarded",
                        hex::encode(actual),
                        hex::encode(hash)
                    ),
                ))
            }
        }
    }

    /// Stores one chunk; completes the blob when every byte has arrived. Under the pending
    /// upload caps ([`PendingUploads`]).
    pub async fn put_chunk(
        &self,
        hash: &Hash,
        offset: u64,
        chunk: Bytes,
    ) -> Result<BlobStatus, GateError> {
        self.put_chunk_from(hash, offset, chunk, false).await
    }

    /// [`Gate::put_chunk`]; `trusted` (a connection authenticated as a registered device by
    /// its client certificate) is not held to the pending upload caps, so that strangers
    /// filling them cannot stop a device's upload.
    pub async fn put_chunk_from(
        &self,
        hash: &Hash,
        offset: u64,
        chunk: Bytes,
        trusted: bool,
    ) -> Result<BlobStatus, GateError> {
        let length = self.blob_length(hash).await?;
        if length > self.max_blob_bytes {
            return Err(blob_err(
                "blob_too_large",
                format!(
                    "blob of {length} bytes is above this server's limit of {}",
                    self.max_blob_bytes
                ),
            ));
        }
        let len = chunk.len() as u64;
        if offset.checked_add(len).is_none_or(|end| end > length) || (len == 0 && length != 0) {
            return Err(blob_err(
                "chunk_out_of_range",
                format!(
                    "chunk [{offset}, {}) is outside the blob's {length} bytes",
                    offset.saturating_add(len)
                ),
            ));
        }
        self.metrics.add("eds_blob_chunk_bytes_total", len);
        if offset == 0 && len == length {
            // The whole blob in one request: verify and store it (create-if-absent, so a blob
            // stored before is left as it is). Wrong bytes are refused and not kept.
            let actual = eds_shared::sign::blob_hash(&chunk);
            if &actual != hash {
                return Err(blob_err(
                    "blob_hash_mismatch",
                    format!(
                        "the uploaded bytes hash to {}, not {}",
                        hex::encode(actual),
                        hex::encode(hash)
                    ),
                ));
            }
            self.store_blob(hash, chunk).await?;
            return Ok(Self::complete_status(hash, length));
        }
        if self.store.exists(&layout::blob(hash)).await? {
            return Ok(Self::complete_status(hash, length));
        }
        if !trusted {
            if let Err(message) = self.uploads.admit(hash, length, len) {
                self.metrics.inc("eds_blob_chunks_over_quota_total");
                return Err(blob_err("over_quota", message));
            }
        }
        let chunk_hash = eds_shared::sign::blob_hash(&chunk);
        self.store
            .put_if_absent(
                &layout::upload_chunk(hash, offset, len, &chunk_hash),
                chunk,
                ObjectClass::State,
            )
            .await?;
        self.status_or_join(hash, length).await
    }

    /// Writes a verified blob as evidence, then deletes every chunk of its upload.
    async fn store_blob(&self, hash: &Hash, data: Bytes) -> Result<(), GateError> {
        self.store
            .put_if_absent(&layout::blob(hash), data, ObjectClass::Evidence)
            .await?;
        self.metrics.inc("eds_blobs_stored_total");
        self.uploads.complete(hash);
        for (_, _, _, k) in self.chunks(hash).await? {
            self.store.delete_state(&k).await?;
        }
        Ok(())
    }

    /// A stored blob's content.
    pub async fn blob_content(&self, hash: &Hash) -> Result<Bytes, GateError> {
        self.store
            .get(&layout::blob(hash))
            .await?
            .ok_or_else(|| GateError::NotFound {
                code: "no_such_blob",
                message: format!("blob {} is not stored (yet)", hex::encode(hash)),
            })
    }
}

/// How a join ended (store failures aside).
enum Joined {
    Complete,
    /// A chunk vanished while reading (a concurrent join completed the blob, or is doing so).
    ChunkGone,
    /// The joined bytes hash to this instead.
    Mismatch(Hash),
}

#[cfg(test)]
mod tests {
    use super::PendingUploads;

    #[test]
    fn pending_upload_caps() {
        let caps = PendingUploads::new(2, 1000);
        let (a, b, c) = ([1u8; 32], [2u8; 32], [3u8; 32]);
        caps.admit(&a, 200, 300).unwrap();
        caps.admit(&b, 400, 300).unwrap();
        let e = caps.admit(&c, 400, 10).unwrap_err();
        assert!(e.contains("max_pending_uploads"), "{e}");
        let e = caps.admit(&a, 200, 600).unwrap_err();
        assert!(e.contains("max_pending_upload_bytes"), "{e}");
        let e = caps.admit(&a, 200, 150).unwrap_err();
        assert!(e.contains("twice its length"), "{e}");
        caps.complete(&a);
        assert_eq!(caps.load(), (1, 300));
        caps.admit(&c, 400, 10).unwrap();
    }

    #[test]
    fn ranges_merge() {
        assert_eq!(
            super::merge(vec![(10, 20), (0, 10), (30, 40), (15, 25)]),
            vec![[0, 25], [30, 40]]
        );
    }
}
