//! Exporting an evidence bundle.

use std::collections::HashSet;
use std::path::Path;

use eds_proto::record::{Hash, Record};
use eds_shared::bundle::BundleWriter;
use eds_shared::chain::BlobSource;

use super::blobs::BlobStore;
use super::{Ledger, LedgerError};

/// A [`BlobSource`] backed by the ledger's blob files: reads the content by hash and re-hashes
/// it, so a blob altered on disk is reported with its actual hash and length.
#[derive(Debug, Clone, Copy)]
pub struct StoreBlobSource<'a> {
    store: &'a BlobStore,
}

impl BlobSource for StoreBlobSource<'_> {
    fn stat(&self, hash: &Hash) -> std::io::Result<Option<(u64, Hash)>> {
        self.store.stat(hash)
    }
}

/// What [`Ledger::export`] wrote.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ExportSummary {
    /// Number of records.
    pub records: u64,
    /// Number of distinct blobs.
    pub blobs: u64,
    /// Number of public keys.
    pub public_keys: usize,
}

impl Ledger {
    /// A [`BlobSource`] over this ledger's blobs.
    pub fn blob_source(&self) -> StoreBlobSource<'_> {
        StoreBlobSource { store: &self.blobs }
    }

    /// Writes an evidence bundle to `out` (which must not exist or be empty): every record in
    /// order, every blob they reference, every public key the ledger has used and the latest
    /// checkpoint (which normally covers every record; after a crash between a record and its
    /// checkpoint it can cover fewer, which the bundle verifier accepts).
    pub fn export(&self, out: &Path) -> Result<ExportSummary, LedgerError> {
        let (len, keys, checkpoint) = {
            let st = self.lock_state()?;
            let note = st.checkpoint.as_ref().map(|c| c.note.clone());
            (st.len(), st.keys.clone(), note)
        };
        if len == 0 {
            return Err(LedgerError::Empty {
                path: self.path.clone(),
            });
        }
        let checkpoint = checkpoint.ok_or_else(|| LedgerError::Checkpoint {
            reason: format!(
                "ledger {} holds {len} records but no signed checkpoint yet (a crash came before \
                 the first one was stored); the next append writes one",
                self.path.display()
            ),
        })?;
        let bundle = |e: &dyn std::fmt::Display| LedgerError::Bundle {
            path: out.to_owned(),
            reason: e.to_string(),
        };
        let mut w = BundleWriter::create(out).map_err(|e| bundle(&e))?;
        let mut seen: HashSet<Hash> = HashSet::new();
        for seq in 0..len {
            let bytes = self
                .get(seq)?
                .ok_or_else(|| self.corrupt(seq, format!("record {seq} is missing")))?;
            let (record, _) = Record::decode(&bytes)
                .map_err(|e| self.corrupt(seq, format!("record does not decode: {e}")))?;
            w.add_record(&bytes).map_err(|e| bundle(&e))?;
            for d in &record.body.blobs {
                if !seen.insert(d.blake3) {
                    continue;
                }
                let content = self.blob(&d.blake3)?.ok_or_else(|| {
                    self.corrupt(
                        seq,
                        format!("blob {} ({}) is missing", d.name, hex::encode(d.blake3)),
                    )
                })?;
                w.add_blob(&content).map_err(|e| bundle(&e))?;
            }
        }
        for k in &keys {
            w.add_public_key(k).map_err(|e| bundle(&e))?;
        }
        w.set_checkpoint(&checkpoint).map_err(|e| bundle(&e))?;
        w.finish().map_err(|e| bundle(&e))?;
        Ok(ExportSummary {
            records: len,
            blobs: seen.len() as u64,
            public_keys: keys.len(),
        })
    }

    pub(crate) fn corrupt(&self, sequence: u64, reason: String) -> LedgerError {
        LedgerError::Corrupt {
            path: self.path.clone(),
            sequence,
            reason,
        }
    }
}
