//! Checkpoints and receipts: a device submits its signed checkpoint (C2SP tlog-checkpoint over
//! its record hashes); the cloud checks it against the stored chain, countersigns it with its
//! own key (an extra signed-note signature line under `cloud_name`) and stores it. The
//! countersigned note is the edge's receipt: proof that the cloud holds every record up to
//! that size. Inclusion proofs are served against any stored checkpoint size.

use bytes::Bytes;
use eds_shared::bundle::device_origin;
use eds_shared::merkle;
use eds_shared::note_sig::{add_signature, verify_checkpoint, verify_note, NoteVerifier};
use serde::Serialize;

use crate::gate::{Gate, GateError};
use crate::layout;
use crate::store::ObjectClass;

/// A countersigned checkpoint.
#[derive(Debug, Clone, Serialize)]
pub struct Receipt {
    /// Device.
    pub device_id: String,
    /// Tree size (records covered).
    pub size: u64,
    /// Merkle root, hex.
    pub root: String,
    /// The signed note, with the device's and the cloud's signatures.
    pub checkpoint: String,
    /// The cloud's public key, hex (verify the countersignature with it).
    pub cloud_public_key: String,
    /// The cloud's signed-note key name.
    pub cloud_name: String,
}

/// An RFC 6962 inclusion proof of one record.
#[derive(Debug, Clone, Serialize)]
pub struct InclusionProof {
    /// Device.
    pub device_id: String,
    /// Record sequence (= leaf index).
    pub sequence: u64,
    /// Tree size the proof is for.
    pub tree_size: u64,
    /// Record hash (the leaf data), hex.
    pub record_hash: String,
    /// Leaf hash `SHA-256(0x00 || record_hash)`, hex.
    pub leaf_hash: String,
    /// Proof hashes, hex, leaf to root.
    pub proof: Vec<String>,
    /// Root of the tree of `tree_size`, hex.
    pub root: String,
}

fn cp_err(code: &'static str, message: String) -> GateError {
    GateError::Checkpoint { code, message }
}

fn records_missing(size: u64, stored: usize) -> GateError {
    cp_err(
        "records_missing",
        format!("checkpoint covers {size} records, {stored} are stored: push the records first"),
    )
}

impl Gate {
    /// Verifies a device checkpoint against the stored chain, countersigns and stores it.
    pub async fn countersign(&self, device: &str, signed: &str) -> Result<Receipt, GateError> {
        let origin = device_origin(device);
        // The size claimed, read before the signatures only to pick the keys in force for it
        // (formats.md §5: a key retired earlier in the chain cannot vouch for a later tree).
        let claimed = eds_proto::note::SignedNote::parse(signed)
            .ok()
            .and_then(|n| eds_proto::checkpoint::Checkpoint::parse(n.text()).ok())
            .map(|cp| cp.size());
        let (keys, hashes) = self
            .with_state(device, |v| {
                let size = claimed.unwrap_or(v.next_sequence());
                (v.checkpoint_signers(size), v.record_hashes().to_vec())
            })
            .await?;
        let note_verifiers = |keys: Vec<ed25519_dalek::VerifyingKey>| -> Vec<NoteVerifier> {
            keys.into_iter()
                .filter_map(|k| NoteVerifier::new(origin.clone(), k).ok())
                .collect()
        };
        let cp = match verify_checkpoint(signed, &note_verifiers(keys)) {
            Ok(cp) => cp,
            Err(e) => {
                // Signed by a registered key the stored chain does not reach yet (no records
                // stored, or a rotation not pushed)? Then the records are what is missing.
                let registered: Vec<_> = self
                    .registry
                    .replay_trust(device)
                    .map(|t| t.iter().map(|(_, (k, _))| *k).collect())
                    .unwrap_or_default();
                match verify_checkpoint(signed, &note_verifiers(registered)) {
                    Ok(cp) if cp.size() > hashes.len() as u64 => {
                        return Err(records_missing(cp.size(), hashes.len()))
                    }
                    _ => {
                        return Err(cp_err(
                            "checkpoint_invalid",
                            format!("checkpoint is not signed by a key of {device:?}'s chain: {e}"),
                        ))
                    }
                }
            }
        };
        if cp.origin() != origin {
            return Err(cp_err(
                "checkpoint_invalid",
                format!("origin {:?} is not {origin:?}", cp.origin()),
            ));
        }
        let n = hashes.len() as u64;
        if cp.size() > n {
            return Err(records_missing(cp.size(), hashes.len()));
        }
        if cp.size() == 0 {
            return Err(cp_err(
                "checkpoint_mismatch",
                "checkpoint of an empty tree".into(),
            ));
        }
        let leaves: Vec<_> = hashes[..cp.size() as usize]
            .iter()
            .map(|h| merkle::leaf_hash(h))
            .collect();
        let root = merkle::root(&leaves);
        if &root != cp.root_hash() {
            // Signed by a key of the stored chain over another history of the same records:
            // the device (or a copy of its ledger rolled back and re-signed) equivocates. The
            // signed note is the proof; keep it.
            let note_hash = *blake3::hash(signed.as_bytes()).as_bytes();
            let key = layout::checkpoint_equivocation(device, cp.size(), &note_hash);
            self.store
                .put_if_absent(&key, Bytes::from(signed.to_owned()), ObjectClass::Evidence)
                .await?;
            self.metrics.inc("eds_equivocations_total");
            tracing::error!(
                alert = "equivocation",
                device,
                size = cp.size(),
                evidence = %key,
                "ALERT: device signed a checkpoint of another history than its stored chain"
            );
            return Err(cp_err(
                "equivocation",
                format!(
                    "checkpoint root for size {} differs from the stored chain's: a \
                     checkpoint signed by this device's key over another history (a rolled-back \
                     or cloned ledger); kept as evidence",
                    cp.size()
                ),
            ));
        }
        let key = layout::checkpoint(device, cp.size());
        if let Some(stored) = self.store.get(&key).await? {
            // Already countersigned (a re-sent checkpoint or receipt): answer with the stored one.
            let text = String::from_utf8_lossy(&stored).into_owned();
            return self.receipt(device, cp.size(), root, text);
        }
        let cosigned = add_signature(signed, &self.cloud_name, &self.cloud_key)
            .map_err(|e| cp_err("checkpoint_invalid", e.to_string()))?;
        self.store
            .put_if_absent(&key, Bytes::from(cosigned.clone()), ObjectClass::Evidence)
            .await?;
        // If another replica stored it first, serve the stored text.
        let stored = self
            .store
            .get(&key)
            .await?
            .map(|b| String::from_utf8_lossy(&b).into_owned());
        self.metrics.inc("eds_checkpoints_countersigned_total");
        self.receipt(device, cp.size(), root, stored.unwrap_or(cosigned))
    }

    /// The receipt for a stored countersigned note, naming the cloud key whose signature it
    /// carries: this replica's key, or one of `cloud_previous_keys` (an earlier key, or another
    /// replica's) when the note was countersigned before or elsewhere.
    fn receipt(
        &self,
        device: &str,
        size: u64,
        root: [u8; 32],
        checkpoint: String,
    ) -> Result<Receipt, GateError> {
        let own = self.cloud_key.verifying_key();
        let signer = std::iter::once(own)
            .chain(self.cloud_previous_keys.iter().copied())
            .find(|k| {
                NoteVerifier::new(self.cloud_name.clone(), *k)
                    .is_ok_and(|v| verify_note(&checkpoint, &[v]).is_ok())
            })
            .ok_or_else(|| GateError::StoredReceiptUnverifiable {
                device: device.to_owned(),
                size,
            })?;
        Ok(Receipt {
            device_id: device.to_owned(),
            size,
            root: hex::encode(root),
            checkpoint,
            cloud_public_key: hex::encode(signer.as_bytes()),
            cloud_name: self.cloud_name.clone(),
        })
    }

    /// The latest stored countersigned checkpoint with size at most `max_size`.
    pub async fn latest_checkpoint(
        &self,
        device: &str,
        max_size: Option<u64>,
    ) -> Result<Option<(u64, String)>, GateError> {
        self.slot(device)?;
        let prefix = layout::checkpoints_prefix(device);
        let mut best: Option<(u64, String)> = None;
        let mut after: Option<String> = None;
        loop {
            let keys = self.store.list(&prefix, after.as_deref(), 1000).await?;
            let Some(last) = keys.last().cloned() else {
                break;
            };
            for k in keys {
                if let Some(size) = layout::record_seq(&k) {
                    if max_size.is_none_or(|m| size <= m) {
                        best = Some((size, k));
                    }
                }
            }
            after = Some(last);
        }
        let Some((size, key)) = best else {
            return Ok(None);
        };
        let text = self.store.get(&key).await?.unwrap_or_default();
        Ok(Some((size, String::from_utf8_lossy(&text).into_owned())))
    }

    /// Inclusion proof of `sequence` in the tree of `size` (default: the latest countersigned
    /// checkpoint's size, else all stored records).
    pub async fn inclusion_proof(
        &self,
        device: &str,
        sequence: u64,
        size: Option<u64>,
    ) -> Result<InclusionProof, GateError> {
        let size = match size {
            Some(s) => Some(s),
            None => self.latest_checkpoint(device, None).await?.map(|(s, _)| s),
        };
        let hashes = self
            .with_state(device, |v| v.record_hashes().to_vec())
            .await?;
        let size = size.unwrap_or(hashes.len() as u64);
        if size > hashes.len() as u64 || sequence >= size {
            return Err(GateError::NotFound {
                code: "no_such_record",
                message: format!(
                    "sequence {sequence} is not in a tree of {size} of {} stored records",
                    hashes.len()
                ),
            });
        }
        let leaves: Vec<_> = hashes[..size as usize]
            .iter()
            .map(|h| merkle::leaf_hash(h))
            .collect();
        let proof =
            merkle::inclusion_proof(&leaves, sequence).map_err(|e| GateError::NotFound {
                code: "no_such_record",
                message: e.to_string(),
            })?;
        Ok(InclusionProof {
            device_id: device.to_owned(),
            sequence,
            tree_size: size,
            record_hash: hex::encode(hashes[sequence as usize]),
            leaf_hash: hex::encode(leaves[sequence as usize]),
            proof: proof.iter().map(hex::encode).collect(),
            root: hex::encode(merkle::root(&leaves)),
        })
    }
}
