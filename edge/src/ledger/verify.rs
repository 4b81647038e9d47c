//! Re-verifying the whole stored chain.
//!
//! Two threads share the work. A reader walks the `records` tree in order, checks that no
//! sequence number is missing, looks up and re-hashes every blob a record references, and folds
//! the record hashes into a Merkle frontier. The caller's thread runs the [`ChainVerifier`]
//! (decoding, chain rules, batched signature checks) on what the reader sends, so blob hashing and
//! Merkle hashing stay off the signature-verification path. Once the chain verifies, the stored
//! state is checked against it: head hash, Merkle root and the latest signed checkpoint (which
//! may cover a prefix of the records after a crash, never more than all of them).

use std::sync::mpsc::{sync_channel, Receiver, SyncSender};

use eds_proto::record::{Hash, Record};
use eds_shared::bundle::device_origin;
use eds_shared::chain::{BlobSource, ChainVerifier, VerifiedChain};
use eds_shared::keys::TrustedKeys;
use eds_shared::merkle::{leaf_hash, Frontier};
use eds_shared::note_sig::{verify_checkpoint, NoteVerifier};
use eds_shared::sign::record_hash;
use sled::IVec;

use super::store::parse_seq_key;
use super::{Ledger, LedgerError};

/// Records per message from the reader to the verifier.
const CHUNK: usize = 256;

/// Result of a blob lookup; an I/O error is carried as text.
type Stat = Result<Option<(u64, Hash)>, String>;

struct Item {
    bytes: IVec,
    stats: Vec<(Hash, Stat)>,
}

enum Msg {
    Records(Vec<Item>),
    Fail(LedgerError),
}

/// Blob answers computed by the reader for one record; anything else is looked up directly.
struct Prefetched<'a> {
    stats: &'a [(Hash, Stat)],
    fallback: &'a dyn BlobSource,
}

impl BlobSource for Prefetched<'_> {
    fn stat(&self, hash: &Hash) -> std::io::Result<Option<(u64, Hash)>> {
        match self.stats.iter().find(|(h, _)| h == hash) {
            Some((_, Ok(v))) => Ok(*v),
            Some((_, Err(e))) => Err(std::io::Error::other(e.clone())),
            None => self.fallback.stat(hash),
        }
    }
}

impl Ledger {
    /// Runs the chain verifier over every stored record (as of the call; records appended
    /// meanwhile are not included), with blobs checked against the blob files, then checks the
    /// stored head, Merkle frontier and latest checkpoint against the verified chain.
    ///
    /// Errors: a gap in the records tree or a head mismatch is [`LedgerError::Corrupt`]; a chain
    /// failure is [`LedgerError::Chain`] (an empty ledger is the verifier's `empty` failure); a
    /// frontier or checkpoint that does not match is [`LedgerError::CheckpointMismatch`].
    pub fn verify(&self, trust: &TrustedKeys) -> Result<VerifiedChain, LedgerError> {
        let (len, head, stored_root, checkpoint) = {
            let st = self.lock_state()?;
            (st.len(), st.head, st.frontier.root(), st.checkpoint.clone())
        };
        let mismatch = |reason: String| LedgerError::CheckpointMismatch { reason };
        let cp_size = checkpoint.as_ref().map_or(0, |c| c.size);
        if cp_size > len {
            return Err(mismatch(format!(
                "the stored checkpoint covers {cp_size} records but the ledger holds {len}"
            )));
        }
        let (chain, frontiers) = std::thread::scope(|s| {
            let (tx, rx) = sync_channel::<Msg>(4);
            let reader = s.spawn(move || self.read_for_verify(len, cp_size, tx));
            let chain = self.run_verifier(rx, trust);
            let frontiers = reader.join().map_err(|_| LedgerError::Poisoned)?;
            Ok::<_, LedgerError>((chain?, frontiers))
        })?;
        if let Some(h) = head {
            if chain.head_hash() != h.hash || chain.len() != len {
                return Err(self.corrupt(
                    h.sequence,
                    "the loaded head differs from the verified chain".into(),
                ));
            }
        }
        let (frontier, cp_root) =
            frontiers.ok_or_else(|| mismatch("Merkle frontier not computed".into()))?;
        if frontier.size() != len || frontier.root() != stored_root {
            return Err(mismatch(format!(
                "stored Merkle frontier root {} differs from the root {} over the {len} records",
                hex::encode(stored_root),
                hex::encode(frontier.root())
            )));
        }
        // No checkpoint at all: possible only when a crash came before the first append's
        // flush completed, so no record was ever acknowledged; the next append writes one.
        let Some(stored) = checkpoint else {
            return Ok(chain);
        };
        let origin = device_origin(chain.device_id().as_str());
        let verifiers = chain
            .signing_keys()
            .iter()
            .chain(std::iter::once(chain.active_key()))
            .map(|k| NoteVerifier::new(origin.clone(), *k))
            .collect::<Result<Vec<_>, _>>()
            .map_err(|e| mismatch(e.to_string()))?;
        let cp =
            verify_checkpoint(&stored.note, &verifiers).map_err(|e| mismatch(e.to_string()))?;
        if cp.origin() != origin
            || cp.size() != stored.size
            || *cp.root_hash() != cp_root
            || stored.root != cp_root
        {
            return Err(mismatch(format!(
                "checkpoint ({}, size {}) does not commit to the first {} of the {len} stored \
                 records",
                cp.origin(),
                cp.size(),
                stored.size
            )));
        }
        Ok(chain)
    }

    /// The verifier side: pushes every record to the chain verifier.
    fn run_verifier(
        &self,
        rx: Receiver<Msg>,
        trust: &TrustedKeys,
    ) -> Result<VerifiedChain, LedgerError> {
        let chain = |source| LedgerError::Chain { source };
        let fallback = self.blob_source();
        let mut verifier = ChainVerifier::new(trust.clone());
        for msg in rx {
            match msg {
                Msg::Records(items) => {
                    for item in &items {
                        let blobs = Prefetched {
                            stats: &item.stats,
                            fallback: &fallback,
                        };
                        verifier.push(&item.bytes, &blobs).map_err(chain)?;
                    }
                }
                Msg::Fail(e) => {
                    // A bad signature before the store problem is the first failure.
                    verifier.finish().map_err(chain)?;
                    return Err(e);
                }
            }
        }
        verifier.finish().map_err(chain)
    }

    /// The reader side: sends the first `len` records with their blob answers; returns the
    /// Merkle frontier over them and the Merkle root over the first `prefix` of them (`None` if
    /// it stopped early).
    fn read_for_verify(
        &self,
        len: u64,
        prefix: u64,
        tx: SyncSender<Msg>,
    ) -> Option<(Frontier, Hash)> {
        let blobs = self.blob_source();
        let mut frontier = Frontier::new();
        let mut prefix_root = frontier.root();
        let mut chunk = Vec::with_capacity(CHUNK);
        let mut expected = 0u64;
        // Records read before a store problem go first: their failures come first.
        let fail = |chunk: Vec<Item>, e: LedgerError| {
            if chunk.is_empty() || tx.send(Msg::Records(chunk)).is_ok() {
                let _ = tx.send(Msg::Fail(e));
            }
            None
        };
        for kv in self.records.iter() {
            if expected == len {
                break;
            }
            let (k, bytes) = match kv {
                Ok(kv) => kv,
                Err(source) => {
                    return fail(
                        chunk,
                        LedgerError::Storage {
                            path: self.path.clone(),
                            source,
                        },
                    )
                }
            };
            match parse_seq_key(&self.path, &k) {
                Ok(seq) if seq == expected => {}
                Ok(_) | Err(_) => {
                    let e = self.corrupt(expected, format!("record {expected} is missing"));
                    return fail(chunk, e);
                }
            }
            let mut stats = Vec::new();
            if let Ok((record, _)) = Record::decode(&bytes) {
                for d in &record.body.blobs {
                    let stat = blobs.stat(&d.blake3).map_err(|e| e.to_string());
                    stats.push((d.blake3, stat));
                }
            }
            if frontier.push(leaf_hash(&record_hash(&bytes))).is_err() {
                return fail(chunk, self.corrupt(expected, "Merkle tree is full".into()));
            }
            chunk.push(Item { bytes, stats });
            if chunk.len() == CHUNK {
                let full = std::mem::replace(&mut chunk, Vec::with_capacity(CHUNK));
                if tx.send(Msg::Records(full)).is_err() {
                    return None;
                }
            }
            expected += 1;
            if expected == prefix {
                prefix_root = frontier.root();
            }
        }
        if expected != len {
            let e = self.corrupt(expected, format!("record {expected} is missing"));
            return fail(chunk, e);
        }
        if !chunk.is_empty() && tx.send(Msg::Records(chunk)).is_err() {
            return None;
        }
        Some((frontier, prefix_root))
    }
}
