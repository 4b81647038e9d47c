//! Building signed device chains for the ingest tests, and an in-process gate over a local WORM
//! store.
#![allow(dead_code)]

use std::sync::Arc;

use ed25519_dalek::SigningKey;
use eds_cloud::api::{app, AppState};
use eds_cloud::config::{DeviceConfig, DeviceKey, Limits};
use eds_cloud::gate::Gate;
use eds_cloud::metrics::Metrics;
use eds_cloud::registry::Registry;
use eds_cloud::store::local::LocalStore;
use eds_cloud::store::ObjectStore;
use eds_proto::record::{BlobDescriptor, DeviceId, RecordBody, RecordKind, GENESIS_PREV_HASH};
use eds_proto::stream;
use eds_shared::keys::key_id;
use eds_shared::sign::{blob_hash, sign_record, SignedRecord};

/// A device: key, id, and the chain it has written so far.
#[derive(Debug)]
pub struct Device {
    pub id: String,
    pub key: SigningKey,
    pub records: Vec<SignedRecord>,
    pub blobs: Vec<Vec<u8>>,
}

impl Device {
    pub fn new(id: &str, seed: u8) -> Self {
        Device {
            id: id.into(),
            key: SigningKey::from_bytes(&[seed; 32]),
            records: Vec::new(),
            blobs: Vec::new(),
        }
    }

    pub fn pubkey_hex(&self) -> String {
        hex::encode(self.key.verifying_key().as_bytes())
    }

    /// The body of the next record (not signed yet).
    pub fn next_body(&self, kind: RecordKind, blobs: &[&[u8]], payload: &[u8]) -> RecordBody {
        let seq = self.records.len() as u64;
        RecordBody {
            kind,
            device_id: DeviceId::new(self.id.clone()).unwrap(),
            key_id: key_id(&self.key.verifying_key()),
            sequence: seq,
            timestamp_ms: 1_765_000_000_000 + seq * 1000,
            prev_hash: self
                .records
                .last()
                .map(|r| r.hash)
                .unwrap_or(GENESIS_PREV_HASH),
            sensor_serial: "SN-1".into(),
            reference_model: None,
            software_version: "eds/test".into(),
            blobs: blobs
                .iter()
                .enumerate()
                .map(|(i, b)| BlobDescriptor {
                    name: format!("blob{i}.bin"),
                    media_type: "application/octet-stream".into(),
                    length: b.len() as u64,
                    blake3: blob_hash(b),
                })
                .collect(),
            payload: payload.to_vec(),
        }
    }

    /// Appends a record (signed with the device key) and returns it.
    pub fn append(&mut self, kind: RecordKind, blobs: &[&[u8]], payload: &[u8]) -> SignedRecord {
        let body = self.next_body(kind, blobs, payload);
        let r = sign_record(body, &self.key).unwrap();
        self.blobs.extend(blobs.iter().map(|b| b.to_vec()));
        self.records.push(r.clone());
        r
    }

    /// A flag record with the conventional JSON payload.
    pub fn flag(&mut self, deviation_mm: f64) -> SignedRecord {
        let payload = serde_json::json!({
            "deviation_mm": deviation_mm,
            "class": "dent",
            "location": {"x_m": 1.5, "y_m": 2.0, "z_m": 0.3},
        });
        self.append(RecordKind::Flag, &[], payload.to_string().as_bytes())
    }

    /// Signed checkpoint over the first `size` records.
    pub fn checkpoint(&self, size: usize) -> String {
        let leaves: Vec<_> = self.records[..size]
            .iter()
            .map(|r| eds_shared::merkle::leaf_hash(&r.hash))
            .collect();
        let origin = eds_shared::bundle::device_origin(&self.id);
        let cp = eds_proto::checkpoint::Checkpoint::new(
            origin.clone(),
            size as u64,
            eds_shared::merkle::root(&leaves),
        )
        .unwrap();
        eds_shared::note_sig::sign_checkpoint(&cp, &origin, &self.key).unwrap()
    }

    pub fn registry_entry(&self, status: &str) -> DeviceConfig {
        DeviceConfig {
            id: self.id.clone(),
            keys: vec![DeviceKey {
                public_key: self.pubkey_hex(),
                status: status.into(),
            }],
            client_cert_sha256: Vec::new(),
        }
    }
}

/// A record stream of the given encoded records.
pub fn stream_of<'a>(records: impl IntoIterator<Item = &'a [u8]>) -> Vec<u8> {
    let mut out = Vec::new();
    stream::write_header(&mut out);
    for r in records {
        stream::write_frame(&mut out, r);
    }
    out
}

/// Stream of a device's records `range`.
pub fn batch(d: &Device, range: std::ops::Range<usize>) -> Vec<u8> {
    stream_of(d.records[range].iter().map(|r| r.bytes.as_slice()))
}

/// A gate over a local store in `dir`, with the given registry entries.
pub fn local_gate(dir: &std::path::Path, devices: &[DeviceConfig]) -> Arc<Gate> {
    let store: Arc<dyn ObjectStore> = Arc::new(LocalStore::open(dir).unwrap());
    gate_over(store, devices)
}

/// A gate over any store.
pub fn gate_over(store: Arc<dyn ObjectStore>, devices: &[DeviceConfig]) -> Arc<Gate> {
    Arc::new(
        Gate::new(
            store,
            Registry::from_devices(devices).unwrap(),
            SigningKey::from_bytes(&[0xc1; 32]),
            "edgesentry/cloud/test".into(),
            None,
            Arc::new(Metrics::default()),
        )
        .with_max_blob_bytes(1 << 20),
    )
}

/// The router over a gate, with small limits so the limit tests are cheap.
pub fn router(gate: Arc<Gate>) -> axum::Router {
    app(AppState {
        gate,
        limits: Limits {
            max_batch_bytes: 1 << 20,
            max_chunk_bytes: 64 * 1024,
            max_blob_bytes: 1 << 20,
            out_of_order_hold_ms: 0,
            beacons_per_device_per_hour: 1200,
            ..Limits::default()
        },
        started: std::time::Instant::now(),
        access: None,
        rate: None,
        request_timeout: std::time::Duration::from_secs(300),
        require_client_cert: false,
    })
}
