//! `eds-cloud bench ingest`: records/s accepted end to end (HTTP → verification gate → store),
//! beside the raw write rate of the same store measured in the same run.
//!
//! The chain is signed before the clock starts (signing is the edge's cost, not ingest's). The
//! peer is the store itself: one create-if-absent write per record (and per blob) of the same
//! sizes, issued with the same concurrency as ingest — the physical limit of a pipeline that must
//! make every record durable.

use std::sync::Arc;
use std::time::Instant;

use bytes::Bytes;
use ed25519_dalek::SigningKey;
use eds_proto::record::{BlobDescriptor, DeviceId, RecordBody, RecordKind, GENESIS_PREV_HASH};
use eds_proto::stream;
use eds_shared::keys::key_id;
use eds_shared::sign::{blob_hash, sign_record};
use serde::Serialize;

use crate::api::{app, AppState};
use crate::config::{DeviceConfig, DeviceKey, Limits, S3Config, StoreConfig};
use crate::gate::Gate;
use crate::metrics::Metrics;
use crate::registry::Registry;
use crate::store::{ObjectClass, ObjectStore};

/// Bench parameters.
#[derive(Debug, Clone)]
pub struct IngestBench {
    /// Records to ingest.
    pub records: usize,
    /// Records per HTTP batch.
    pub batch: usize,
    /// Bytes of the blob attached to every record (0: none).
    pub blob_bytes: usize,
    /// Where to store.
    pub store: StoreConfig,
}

/// Results.
#[derive(Debug, Clone, Serialize)]
pub struct IngestResult {
    /// `local` or `s3`.
    pub store: &'static str,
    /// Records ingested.
    pub records: usize,
    /// Blob bytes per record.
    pub blob_bytes: usize,
    /// Records per second accepted end to end (records and their blobs stored).
    pub ingest_records_per_s: f64,
    /// Store writes per second of the same objects, straight to the store.
    pub raw_store_records_per_s: f64,
    /// `ingest / raw`.
    pub ratio: f64,
}

fn chain(n: usize, blob_bytes: usize) -> (Vec<Vec<u8>>, Vec<Vec<u8>>, SigningKey) {
    let key = SigningKey::from_bytes(&[0x42; 32]);
    let mut prev = GENESIS_PREV_HASH;
    let (mut recs, mut blobs) = (Vec::with_capacity(n), Vec::new());
    for seq in 0..n as u64 {
        let mut descs = Vec::new();
        if blob_bytes > 0 {
            let mut b = vec![0u8; blob_bytes];
            b[..8].copy_from_slice(&seq.to_be_bytes());
            descs.push(BlobDescriptor {
                name: "report.json".into(),
                media_type: "application/json".into(),
                length: b.len() as u64,
                blake3: blob_hash(&b),
            });
            blobs.push(b);
        }
        let body = RecordBody {
            kind: RecordKind::Sweep,
            device_id: DeviceId::new("bench-01").expect("id"),
            key_id: key_id(&key.verifying_key()),
            sequence: seq,
            timestamp_ms: 1_765_000_000_000 + seq,
            prev_hash: prev,
            sensor_serial: "BENCH".into(),
            reference_model: None,
            software_version: "eds-cloud/bench".into(),
            blobs: descs,
            payload: vec![],
        };
        let r = sign_record(body, &key).expect("valid");
        prev = r.hash;
        recs.push(r.bytes);
    }
    (recs, blobs, key)
}

/// Runs the bench (inside a multi-threaded tokio runtime).
pub async fn run(b: &IngestBench) -> anyhow::Result<IngestResult> {
    let (records, blobs, key) = chain(b.records, b.blob_bytes);
    let store: Arc<dyn ObjectStore> = crate::server::open_store(&b.store).await?;
    let registry = Registry::from_devices(&[DeviceConfig {
        id: "bench-01".into(),
        keys: vec![DeviceKey {
            public_key: hex::encode(key.verifying_key().as_bytes()),
            status: "active".into(),
        }],
        client_cert_sha256: Vec::new(),
    }])?;
    let gate = Arc::new(Gate::new(
        store.clone(),
        registry,
        SigningKey::from_bytes(&[0x43; 32]),
        "edgesentry/cloud/bench".into(),
        None,
        Arc::new(Metrics::default()),
    ));
    let state = AppState {
        gate,
        limits: Limits::default(),
        started: Instant::now(),
        access: None,
        rate: None,
        request_timeout: std::time::Duration::from_secs(300),
        require_client_cert: false,
    };
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await?;
    let addr = listener.local_addr()?;
    let server = tokio::spawn(async move { axum::serve(listener, app(state)).await });
    let client = reqwest::Client::new();
    let base = format!("http://{addr}");

    let t = Instant::now();
    for (i, chunk) in records.chunks(b.batch).enumerate() {
        let mut body = Vec::new();
        stream::write_header(&mut body);
        for r in chunk {
            stream::write_frame(&mut body, r);
        }
        let resp = client
            .post(format!("{base}/v1/devices/bench-01/records"))
            .header("content-type", crate::api::RECORDS_MEDIA_TYPE)
            .body(body)
            .send()
            .await?;
        anyhow::ensure!(
            resp.status().is_success(),
            "batch {i}: {}",
            resp.text().await?
        );
        // Blobs of the batch, in parallel (as an uplink would keep several chunks in flight).
        let start = i * b.batch;
        let puts = blobs.iter().skip(start).take(chunk.len()).map(|blob| {
            let url = format!("{base}/v1/blobs/{}/chunks/0", hex::encode(blob_hash(blob)));
            let req = client.put(url).body(blob.clone());
            async move { req.send().await }
        });
        for r in futures::future::join_all(puts).await {
            let r = r?;
            anyhow::ensure!(r.status().is_success(), "blob: {}", r.text().await?);
        }
    }
    let ingest_s = t.elapsed().as_secs_f64();
    server.abort();

    // Peer: the same objects written straight to the store, same shape of concurrency.
    let t = Instant::now();
    for (i, chunk) in records.chunks(b.batch).enumerate() {
        for (j, r) in chunk.iter().enumerate() {
            let key = format!("bench-raw/records/{:020}", i * b.batch + j);
            store
                .put_if_absent(&key, Bytes::copy_from_slice(r), ObjectClass::Evidence)
                .await?;
        }
        let start = i * b.batch;
        let puts = blobs
            .iter()
            .enumerate()
            .skip(start)
            .take(chunk.len())
            .map(|(k, blob)| {
                let store = store.clone();
                let blob = Bytes::copy_from_slice(blob);
                async move {
                    store
                        .put_if_absent(
                            &format!("bench-raw/blobs/{k:020}"),
                            blob,
                            ObjectClass::Evidence,
                        )
                        .await
                }
            });
        for r in futures::future::join_all(puts).await {
            r?;
        }
    }
    let raw_s = t.elapsed().as_secs_f64();
    let n = b.records as f64;
    Ok(IngestResult {
        store: store.backend(),
        records: b.records,
        blob_bytes: b.blob_bytes,
        ingest_records_per_s: n / ingest_s,
        raw_store_records_per_s: n / raw_s,
        ratio: raw_s / ingest_s,
    })
}

/// An S3 config for a fresh bench bucket on `endpoint` (moto / MinIO).
pub fn s3_bench_config(endpoint: &str) -> S3Config {
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos())
        .unwrap_or(0);
    S3Config {
        bucket: format!("eds-bench-{nanos}"),
        endpoint: Some(endpoint.to_owned()),
        region: "us-east-1".into(),
        force_path_style: true,
        retention_days: 1,
        create_bucket: true,
    }
}
