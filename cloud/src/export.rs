//! Reading the stored chain back: record ranges, and evidence bundles (docs/formats.md §6) as a
//! tar archive that `eds-verify` accepts once unpacked.

use bytes::Bytes;
use eds_proto::record::Record;
use eds_proto::stream;
use eds_shared::bundle::BundleWriter;
use futures::{StreamExt, TryStreamExt};

use crate::gate::{Gate, GateError};
use crate::layout;

/// Reads in flight at once when fetching many objects.
const PARALLEL_GETS: usize = 32;

impl Gate {
    /// Stored records `from..=to` (clamped to the head), encoded.
    pub async fn records(
        &self,
        device: &str,
        from: u64,
        to: Option<u64>,
    ) -> Result<Vec<Bytes>, GateError> {
        let n = self.with_state(device, |v| v.next_sequence()).await?;
        let end = to.map_or(n, |t| t.saturating_add(1).min(n));
        if from >= end {
            return Ok(Vec::new());
        }
        let store = self.store.clone();
        futures::stream::iter(from..end)
            .map(|seq| {
                let store = store.clone();
                let key = layout::record(device, seq);
                async move {
                    store.get(&key).await?.ok_or_else(|| GateError::NotFound {
                        code: "no_such_record",
                        message: format!("{key} is missing from the store"),
                    })
                }
            })
            .buffered(PARALLEL_GETS)
            .try_collect()
            .await
    }

    /// Stored records as a record stream (`EDSRECS1` framing).
    pub async fn records_stream(
        &self,
        device: &str,
        from: u64,
        to: Option<u64>,
    ) -> Result<Vec<u8>, GateError> {
        let mut out = Vec::new();
        stream::write_header(&mut out);
        for r in self.records(device, from, to).await? {
            stream::write_frame(&mut out, &r);
        }
        Ok(out)
    }

    /// An evidence bundle of records `0..=to` (default: all), with their blobs, the signing
    /// keys and the latest countersigned checkpoint that covers no more than those records, as
    /// a tar archive of a folder named `bundle/`.
    pub async fn export_bundle(&self, device: &str, to: Option<u64>) -> Result<Vec<u8>, GateError> {
        let records = self.records(device, 0, to).await?;
        if records.is_empty() {
            return Err(GateError::NotFound {
                code: "no_records",
                message: format!("no records stored for {device:?}"),
            });
        }
        let chain_keys = self
            .with_state(device, |v| v.signing_keys().to_vec())
            .await?;
        let checkpoint = self
            .latest_checkpoint(device, Some(records.len() as u64))
            .await?;
        // The keys that signed the exported records only (in order of first use): with `to`
        // before a rotation, a later key is not part of this bundle's chain, and eds-verify
        // rejects a bundle listing it (`manifest_mismatch`, docs/formats.md §5.3).
        let mut keys = Vec::new();
        let mut blob_hashes = Vec::new();
        for r in &records {
            if let Ok((rec, _)) = Record::decode(r) {
                blob_hashes.extend(rec.body.blobs.iter().map(|b| b.blake3));
                if let Some(k) = chain_keys
                    .iter()
                    .find(|k| eds_shared::keys::key_id(k) == rec.body.key_id)
                {
                    if !keys.contains(k) {
                        keys.push(*k);
                    }
                }
            }
        }
        blob_hashes.sort();
        blob_hashes.dedup();
        let store = self.store.clone();
        let blobs: Vec<Option<Bytes>> = futures::stream::iter(blob_hashes)
            .map(|h| {
                let store = store.clone();
                async move { store.get(&layout::blob(&h)).await }
            })
            .buffered(PARALLEL_GETS)
            .try_collect()
            .await?;
        tokio::task::block_in_place(|| {
            let io = |e: std::io::Error| {
                GateError::Store(crate::store::StoreError::Backend(format!("bundle: {e}")))
            };
            let tmp = tempfile::tempdir().map_err(io)?;
            let dir = tmp.path().join("bundle");
            let bundle_err = |e: eds_shared::bundle::BundleError| {
                GateError::Store(crate::store::StoreError::Backend(e.to_string()))
            };
            let mut w = BundleWriter::create(&dir).map_err(bundle_err)?;
            for r in &records {
                w.add_record(r).map_err(bundle_err)?;
            }
            // Blobs not (yet) uploaded are simply absent: eds-verify then says blob_missing.
            for b in blobs.iter().flatten() {
                w.add_blob(b).map_err(bundle_err)?;
            }
            for k in &keys {
                w.add_public_key(k).map_err(bundle_err)?;
            }
            if let Some((_, text)) = &checkpoint {
                w.set_checkpoint(text).map_err(bundle_err)?;
            }
            w.finish().map_err(bundle_err)?;
            let mut tar = tar::Builder::new(Vec::new());
            tar.append_dir_all("bundle", &dir).map_err(io)?;
            tar.into_inner().map_err(io)
        })
    }
}
