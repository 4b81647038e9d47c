//! Exporting an evidence bundle.

use std::collections::HashSet;
use std::path::Path;

use eds_proto::record::{Hash, Record};
use eds_shared::bundle::BundleWriter;
use eds_shared::chain::BlobSource;
use eds_shared::sign::blob_hash;

use super::{Ledger, LedgerError};

/// A [`BlobSource`] backed by the ledger's `blobs` tree: looks the content up by hash and
/// re-hashes it, so a blob altered in the store is reported with its actual hash.
#[derive(Debug, Clone, Copy)]
pub struct TreeBlobSource<'a> {
    tree: &'a sled::Tree,
}

impl BlobSource for TreeBlobSource<'_> {
    fn stat(&self, hash: &Hash) -> std::io::Result<Option<(u64, Hash)>> {
        match self.tree.get(hash) {
            Ok(Some(v)) => Ok(Some((v.len() as u64, blob_hash(&v)))),
            Ok(None) => Ok(None),
            Err(e) => Err(std::io::Error::other(e)),
        }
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
    pub fn blob_source(&self) -> TreeBlobSource<'_> {
        TreeBlobSource { tree: &self.blobs }
    }

    /// Writes an evidence bundle to `out` (which must not exist or be empty): every record in
    /// order, every blob they reference, every public key the ledger has used and the latest
    /// checkpoint.
    pub fn export(&self, out: &Path) -> Result<ExportSummary, LedgerError> {
        let (len, keys, checkpoint) = {
            let st = self.lock_state()?;
            (st.len(), st.keys.clone(), st.checkpoint.clone())
        };
        let checkpoint = match checkpoint {
            Some(c) if len > 0 => c,
            _ => {
                return Err(LedgerError::Empty {
                    path: self.path.clone(),
                })
            }
        };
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
