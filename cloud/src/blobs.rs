//! Resumable blob uploads. A blob is accepted only when a stored, verified record references its
//! BLAKE3 (`blobrefs/{hash}`, written with the record), and only with exactly the length and
//! hash that record states.
//!
//! The client asks `GET /v1/blobs/{hash}` what the server has (the received byte ranges) and
//! sends the rest as chunks `PUT /v1/blobs/{hash}/chunks/{offset}`. Each chunk is kept as a
//! state object until the ranges cover the whole blob; then the chunks are joined, the BLAKE3
//! is checked, the blob is written as evidence and the chunks are deleted. A chunk that was
//! acknowledged is never needed again, so a cut link costs at most the chunk in flight.

use bytes::Bytes;
use eds_proto::record::Hash;
use serde::{Deserialize, Serialize};

use crate::gate::{Gate, GateError};
use crate::layout;
use crate::store::ObjectClass;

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
}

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

    async fn chunks(&self, hash: &Hash) -> Result<Vec<(u64, u64, String)>, GateError> {
        let prefix = layout::upload_prefix(hash);
        let mut out = Vec::new();
        let mut after: Option<String> = None;
        loop {
            let keys = self.store.list(&prefix, after.as_deref(), 1000).await?;
            let Some(last) = keys.last().cloned() else {
                break;
            };
            for k in keys {
                if let Some((o, l)) = layout::upload_chunk_range(&k) {
                    out.push((o, l, k));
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
        }
    }

    async fn status_or_join(&self, hash: &Hash, length: u64) -> Result<BlobStatus, GateError> {
        // A join that finds a chunk gone (a concurrent join finished or discarded the upload)
        // looks again; a store that keeps listing chunks it cannot read gets three tries.
        let mut attempts = 0;
        loop {
            if self.store.exists(&layout::blob(hash)).await? {
                return Ok(Self::complete_status(hash, length));
            }
            let chunks = self.chunks(hash).await?;
            let received = merge(chunks.iter().map(|(o, l, _)| (*o, o + l)).collect());
            let have: u64 = received.iter().map(|[s, e]| e - s).sum();
            let missing_bytes = length - have.min(length);
            attempts += 1;
            if missing_bytes == 0 && attempts <= 3 {
                if self.join(hash, length, chunks).await? {
                    return Ok(Self::complete_status(hash, length));
                }
                continue;
            }
            return Ok(BlobStatus {
                hash: hex::encode(hash),
                length,
                complete: false,
                received,
                missing_bytes,
            });
        }
    }

    /// Joins chunks that cover the whole blob, checks the hash and stores it. Returns false
    /// when a chunk vanished while reading (another replica finished or discarded the upload):
    /// nothing is judged then, the caller re-reads the status.
    async fn join(
        &self,
        hash: &Hash,
        length: u64,
        mut chunks: Vec<(u64, u64, String)>,
    ) -> Result<bool, GateError> {
        chunks.sort();
        let mut data = Vec::with_capacity(length as usize);
        for (o, l, key) in &chunks {
            if o + l <= data.len() as u64 {
                continue;
            }
            let Some(bytes) = self.store.get(key).await? else {
                return Ok(self.store.exists(&layout::blob(hash)).await?);
            };
            let skip = (data.len() as u64).saturating_sub(*o) as usize;
            data.extend_from_slice(bytes.get(skip..).unwrap_or_default());
        }
        let keys: Vec<String> = chunks.into_iter().map(|(_, _, k)| k).collect();
        self.finish_blob(hash, Bytes::from(data), &keys).await?;
        Ok(true)
    }

    /// Stores one chunk; completes the blob when every byte has arrived.
    pub async fn put_chunk(
        &self,
        hash: &Hash,
        offset: u64,
        chunk: Bytes,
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
            // stored before is left as it is).
            self.finish_blob(hash, chunk, &[]).await?;
            return Ok(Self::complete_status(hash, length));
        }
        if self.store.exists(&layout::blob(hash)).await? {
            return Ok(Self::complete_status(hash, length));
        }
        self.store
            .put_if_absent(
                &layout::upload_chunk(hash, offset, len),
                chunk,
                ObjectClass::State,
            )
            .await?;
        self.status_or_join(hash, length).await
    }

    async fn finish_blob(
        &self,
        hash: &Hash,
        data: Bytes,
        chunk_keys: &[String],
    ) -> Result<(), GateError> {
        let actual = eds_shared::sign::blob_hash(&data);
        if &actual != hash {
            for k in chunk_keys {
                self.store.delete_state(k).await?;
            }
            return Err(blob_err(
                "blob_hash_mismatch",
                format!(
                    "the uploaded bytes hash to {}, not {}; upload discarded",
                    hex::encode(actual),
                    hex::encode(hash)
                ),
            ));
        }
        self.store
            .put_if_absent(&layout::blob(hash), data, ObjectClass::Evidence)
            .await?;
        self.metrics.inc("eds_blobs_stored_total");
        for k in chunk_keys {
            self.store.delete_state(k).await?;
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

#[cfg(test)]
mod tests {
    #[test]
    fn ranges_merge() {
        assert_eq!(
            super::merge(vec![(10, 20), (0, 10), (30, 40), (15, 25)]),
            vec![[0, 25], [30, 40]]
        );
    }
}
