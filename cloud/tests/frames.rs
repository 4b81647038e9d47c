//! The uplink frames at the ingest API, in process (axum `oneshot`) over a local WORM store:
//! signed flag frames (verified, kept, their flag published once per sink whichever of frame
//! and record arrives first) and unauthenticated beacons (authenticated by the stored record
//! later), with one test per rejection code.

mod support;

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};

use async_trait::async_trait;
use axum::body::Body;
use axum::http::{Request, StatusCode};
use ed25519_dalek::SigningKey;
use eds_cloud::config::{DeviceConfig, DeviceKey};
use eds_cloud::flags::{FlagEvent, FlagSink, Outbox, SinkError};
use eds_cloud::gate::Gate;
use eds_cloud::layout;
use eds_cloud::metrics::Metrics;
use eds_cloud::registry::Registry;
use eds_cloud::store::local::LocalStore;
use eds_cloud::store::ObjectStore;
use eds_proto::frames::{Beacon, BeaconAlert, FlagFrame, BEACON_LEN};
use eds_proto::record::{KeyRotation, RecordKind};
use eds_shared::frames::{beacon_from_record, flag_frame_from_record, sign_flag_frame};
use eds_shared::keys::key_id;
use eds_shared::sign::SignedRecord;
use http_body_util::BodyExt;
use serde_json::{json, Value};
use support::*;
use tower::ServiceExt;

// ---- helpers ----------------------------------------------------------------------------

/// A sink in this process that records every event it took; it can be switched off.
#[derive(Debug, Default)]
struct RecordingSink {
    down: AtomicBool,
    took: Mutex<Vec<FlagEvent>>,
}

impl RecordingSink {
    fn took(&self) -> Vec<FlagEvent> {
        self.took.lock().unwrap().clone()
    }
}

#[async_trait]
impl FlagSink for RecordingSink {
    fn name(&self) -> &'static str {
        "recording"
    }
    async fn publish(&self, e: &FlagEvent) -> Result<(), SinkError> {
        if self.down.load(Ordering::SeqCst) {
            return Err(SinkError::NotConnected("switched off".into()));
        }
        self.took.lock().unwrap().push(e.clone());
        Ok(())
    }
}

/// An ingest service with a flag outbox publishing to a [`RecordingSink`].
struct Service {
    app: axum::Router,
    store: Arc<dyn ObjectStore>,
    outbox: Arc<Outbox>,
    sink: Arc<RecordingSink>,
    _dir: tempfile::TempDir,
}

fn service(devices: &[DeviceConfig]) -> Service {
    service_with(devices, u32::MAX)
}

fn service_with(devices: &[DeviceConfig], beacon_quota: u32) -> Service {
    let dir = tempfile::tempdir().unwrap();
    let store: Arc<dyn ObjectStore> = Arc::new(LocalStore::open(dir.path()).unwrap());
    let sink = Arc::new(RecordingSink::default());
    let outbox = Arc::new(Outbox::new(
        store.clone(),
        vec![sink.clone() as Arc<dyn FlagSink>],
    ));
    let gate = Gate::new(
        store.clone(),
        Registry::from_devices(devices).unwrap(),
        SigningKey::from_bytes(&[0xc1; 32]),
        "edgesentry/cloud/test".into(),
        Some(outbox.clone()),
        Arc::new(Metrics::default()),
    )
    .with_beacon_quota(beacon_quota);
    Service {
        app: router(Arc::new(gate)),
        store,
        outbox,
        sink,
        _dir: dir,
    }
}

async fn call(app: &axum::Router, method: &str, uri: &str, body: Vec<u8>) -> (StatusCode, Value) {
    let req = Request::builder()
        .method(method)
        .uri(uri)
        .body(Body::from(body))
        .unwrap();
    let resp = app.clone().oneshot(req).await.unwrap();
    let status = resp.status();
    let bytes = resp.into_body().collect().await.unwrap().to_bytes();
    let v = serde_json::from_slice(&bytes)
        .unwrap_or_else(|_| json!({"raw": String::from_utf8_lossy(&bytes)}));
    (status, v)
}

fn code(v: &Value) -> &str {
    v["error"]["code"].as_str().unwrap_or("<none>")
}

/// A device with a four-record chain whose last record (sequence 3) is a flag.
fn device_with_flag(id: &str, seed: u8) -> Device {
    let mut d = Device::new(id, seed);
    d.append(RecordKind::MissionStart, &[], b"");
    d.append(RecordKind::Sweep, &[], b"");
    d.append(RecordKind::Sweep, &[], b"");
    d.flag(31.5);
    d
}

/// The flag frame of `record`, signed with `key`.
fn frame_of(record: &SignedRecord, key: &SigningKey) -> Vec<u8> {
    let mut frame = flag_frame_from_record(&record.record, &record.hash).unwrap();
    frame.key_id = key_id(&key.verifying_key());
    sign_flag_frame(&frame, key).unwrap()
}

async fn post_frame(s: &Service, device: &str, frame: Vec<u8>) -> (StatusCode, Value) {
    call(
        &s.app,
        "POST",
        &format!("/v1/devices/{device}/flag-frames"),
        frame,
    )
    .await
}

async fn push(s: &Service, d: &Device, range: std::ops::Range<usize>) {
    let (status, v) = call(
        &s.app,
        "POST",
        &format!("/v1/devices/{}/records", d.id),
        batch(d, range),
    )
    .await;
    assert_eq!(status, StatusCode::OK, "{v}");
}

async fn stored_keys(s: &Service, prefix: &str) -> Vec<String> {
    s.store.list(prefix, None, 1000).await.unwrap()
}

async fn metrics(s: &Service) -> String {
    let req = Request::builder()
        .uri("/metrics")
        .body(Body::empty())
        .unwrap();
    let resp = s.app.clone().oneshot(req).await.unwrap();
    let bytes = resp.into_body().collect().await.unwrap().to_bytes();
    String::from_utf8(bytes.to_vec()).unwrap()
}

// ---- flag frames ------------------------------------------------------------------------

#[tokio::test(flavor = "multi_thread")]
async fn flag_frame_is_verified_kept_and_its_flag_published_as_provisional() {
    let d = device_with_flag("vessel-01", 1);
    let s = service(&[d.registry_entry("active")]);
    let flag = &d.records[3];
    let frame = frame_of(flag, &d.key);

    let (status, v) = post_frame(&s, &d.id, frame.clone()).await;
    assert_eq!(status, StatusCode::ACCEPTED, "{v}");
    assert_eq!(
        v,
        json!({"record_hash": hex::encode(flag.hash), "sequence": 3, "status": "queued"})
    );
    let evidence = layout::flag_frame(&d.id, 3, &flag.hash);
    assert_eq!(
        s.store.get(&evidence).await.unwrap().unwrap().as_ref(),
        frame.as_slice()
    );
    assert_eq!(
        stored_keys(&s, layout::OUTBOX_PREFIX).await,
        [layout::outbox(&flag.hash)]
    );

    let stats = s.outbox.run_once().await.unwrap();
    assert_eq!((stats.published, stats.completed), (1, 1), "{stats:?}");
    let took = s.sink.took();
    assert_eq!(took.len(), 1);
    let event = serde_json::to_value(&took[0]).unwrap();
    assert_eq!(
        event,
        json!({
            "device_id": "vessel-01",
            "sequence": 3,
            "timestamp_ms": 1_765_000_003_000u64,
            "location": {"x_m": 1.5, "y_m": 2.0, "z_m": 0.3},
            "deviation_mm": 31.5,
            "class": "dent",
            "record_hash": hex::encode(flag.hash),
            "provisional": true,
        })
    );
    // The same JSON as the stored record's event, but for "provisional".
    let mut from_record =
        serde_json::to_value(FlagEvent::from_record(&flag.record, &flag.hash)).unwrap();
    from_record["provisional"] = true.into();
    assert_eq!(event, from_record);

    // Re-sent: acknowledged again, nothing new.
    let (status, v) = post_frame(&s, &d.id, frame).await;
    assert_eq!(
        (status, v["status"].as_str()),
        (StatusCode::ACCEPTED, Some("duplicate"))
    );
    s.outbox.run_once().await.unwrap();
    assert_eq!(s.sink.took().len(), 1);
    let m = metrics(&s).await;
    assert!(
        m.contains("eds_flag_frames_total{status=\"queued\"} 1"),
        "{m}"
    );
    assert!(
        m.contains("eds_flag_frames_total{status=\"duplicate\"} 1"),
        "{m}"
    );
}

#[tokio::test(flavor = "multi_thread")]
async fn flag_is_published_once_when_the_frame_arrives_before_the_record() {
    let d = device_with_flag("vessel-01", 1);
    let s = service(&[d.registry_entry("active")]);
    let flag = &d.records[3];
    push(&s, &d, 0..1).await; // the chain lags: only the genesis record is stored

    let (status, v) = post_frame(&s, &d.id, frame_of(flag, &d.key)).await;
    assert_eq!(
        (status, v["status"].as_str()),
        (StatusCode::ACCEPTED, Some("queued"))
    );
    s.outbox.run_once().await.unwrap();
    assert_eq!(s.sink.took().len(), 1);
    assert!(s.sink.took()[0].provisional);

    // The record arrives over the wide link: it enqueues the same record hash, the delivery
    // marker says the sink has it, and nothing is published again.
    push(&s, &d, 1..4).await;
    let stats = s.outbox.run_once().await.unwrap();
    assert_eq!((stats.published, stats.completed), (0, 1), "{stats:?}");
    assert_eq!(s.sink.took().len(), 1);
    assert!(stored_keys(&s, layout::OUTBOX_PREFIX).await.is_empty());

    // A late copy of the frame after the record: a duplicate, not queued again.
    let (status, v) = post_frame(&s, &d.id, frame_of(flag, &d.key)).await;
    assert_eq!(
        (status, v["status"].as_str()),
        (StatusCode::ACCEPTED, Some("duplicate"))
    );
    assert!(stored_keys(&s, layout::OUTBOX_PREFIX).await.is_empty());
    s.outbox.run_once().await.unwrap();
    assert_eq!(s.sink.took().len(), 1);
}

#[tokio::test(flavor = "multi_thread")]
async fn flag_is_published_once_when_the_record_arrives_while_the_frame_is_pending() {
    let d = device_with_flag("vessel-01", 1);
    let s = service(&[d.registry_entry("active")]);
    let flag = &d.records[3];
    s.sink.down.store(true, Ordering::SeqCst);
    let (status, _) = post_frame(&s, &d.id, frame_of(flag, &d.key)).await;
    assert_eq!(status, StatusCode::ACCEPTED);
    s.outbox.run_once().await.unwrap();
    push(&s, &d, 0..4).await;
    s.sink.down.store(false, Ordering::SeqCst);
    let stats = s.outbox.run_once().await.unwrap();
    assert_eq!((stats.published, stats.pending), (1, 0), "{stats:?}");
    assert_eq!(s.sink.took().len(), 1);
    s.outbox.run_once().await.unwrap();
    assert_eq!(s.sink.took().len(), 1);
}

#[tokio::test(flavor = "multi_thread")]
async fn flag_is_published_once_when_the_record_arrives_first() {
    let d = device_with_flag("vessel-01", 1);
    let s = service(&[d.registry_entry("active")]);
    push(&s, &d, 0..4).await;
    s.outbox.run_once().await.unwrap();
    assert_eq!(s.sink.took().len(), 1);
    assert!(!s.sink.took()[0].provisional);
    let (status, v) = post_frame(&s, &d.id, frame_of(&d.records[3], &d.key)).await;
    assert_eq!(
        (status, v["status"].as_str()),
        (StatusCode::ACCEPTED, Some("duplicate"))
    );
    s.outbox.run_once().await.unwrap();
    assert_eq!(s.sink.took().len(), 1);
}

#[tokio::test(flavor = "multi_thread")]
async fn flag_frame_after_a_rotation_is_signed_by_the_new_key_only() {
    let mut d = Device::new("vessel-01", 1);
    d.append(RecordKind::MissionStart, &[], b"");
    let new_key = SigningKey::from_bytes(&[2; 32]);
    let rotation = KeyRotation {
        new_public_key: new_key.verifying_key().to_bytes(),
    };
    d.append(RecordKind::KeyRotation, &[], &rotation.encode());
    let old_key = std::mem::replace(&mut d.key, new_key.clone());
    let flag = d.flag(12.0);
    let s = service(&[DeviceConfig {
        id: d.id.clone(),
        keys: vec![DeviceKey {
            public_key: hex::encode(old_key.verifying_key().as_bytes()),
            status: "active".into(),
        }],
        client_cert_sha256: Vec::new(),
    }]);
    // Before the rotation record is stored, the cloud does not know the new key.
    let (status, v) = post_frame(&s, &d.id, frame_of(&flag, &new_key)).await;
    assert_eq!(
        (status, code(&v)),
        (StatusCode::UNPROCESSABLE_ENTITY, "unknown_key")
    );
    push(&s, &d, 0..2).await;
    let (status, v) = post_frame(&s, &d.id, frame_of(&flag, &new_key)).await;
    assert_eq!(status, StatusCode::ACCEPTED, "{v}");
    // The retired key no longer signs frames for sequences after the rotation.
    let (status, v) = post_frame(&s, &d.id, frame_of(&flag, &old_key)).await;
    assert_eq!(
        (status, code(&v)),
        (StatusCode::UNPROCESSABLE_ENTITY, "revoked_key")
    );
    assert_eq!(v["error"]["sequence"], 2);
}

#[tokio::test(flavor = "multi_thread")]
async fn flag_frame_rejections_have_stable_codes_and_write_nothing() {
    let d = device_with_flag("vessel-01", 1);
    let other = device_with_flag("vessel-02", 2);
    let s = service(&[d.registry_entry("active"), other.registry_entry("revoked")]);
    let flag = &d.records[3];
    let good = frame_of(flag, &d.key);

    let mut bad_magic = good.clone();
    bad_magic[0] = b'X';
    let mut bad_signature = good.clone();
    *bad_signature.last_mut().unwrap() ^= 1;
    let mut trailing = good.clone();
    trailing.push(0);
    let stranger = SigningKey::from_bytes(&[0x58; 32]);
    let cases: Vec<(&str, Vec<u8>, StatusCode, &str)> = vec![
        (
            "nobody",
            good.clone(),
            StatusCode::NOT_FOUND,
            "unknown_device",
        ),
        (&d.id, bad_magic, StatusCode::BAD_REQUEST, "malformed"),
        (
            &d.id,
            good[..100].to_vec(),
            StatusCode::BAD_REQUEST,
            "truncated",
        ),
        (&d.id, vec![], StatusCode::BAD_REQUEST, "truncated"),
        (&d.id, trailing, StatusCode::BAD_REQUEST, "trailing_bytes"),
        (
            &other.id,
            good.clone(),
            StatusCode::UNPROCESSABLE_ENTITY,
            "device_mismatch",
        ),
        (
            &d.id,
            frame_of(flag, &stranger),
            StatusCode::UNPROCESSABLE_ENTITY,
            "unknown_key",
        ),
        (
            &other.id,
            frame_of(&other.records[3], &other.key),
            StatusCode::UNPROCESSABLE_ENTITY,
            "revoked_key",
        ),
        (
            &d.id,
            bad_signature,
            StatusCode::UNPROCESSABLE_ENTITY,
            "bad_signature",
        ),
        (
            &d.id,
            vec![0; 2048],
            StatusCode::PAYLOAD_TOO_LARGE,
            "body_too_large",
        ),
    ];
    for (device, body, want_status, want_code) in cases {
        let (status, v) = post_frame(&s, device, body).await;
        assert_eq!((status, code(&v)), (want_status, want_code), "{v}");
    }
    assert!(stored_keys(&s, "flagframes/").await.is_empty());
    assert!(stored_keys(&s, layout::OUTBOX_PREFIX).await.is_empty());
    let m = metrics(&s).await;
    assert!(
        m.contains("eds_flag_frames_rejected_total{code=\"bad_signature\"} 1"),
        "{m}"
    );
}

#[tokio::test(flavor = "multi_thread")]
async fn flag_frame_naming_another_record_than_the_stored_one_is_an_equivocation() {
    let d = device_with_flag("vessel-01", 1);
    let s = service(&[d.registry_entry("active")]);
    push(&s, &d, 0..4).await;
    // The device signs a frame for a different flag record at the stored sequence 3.
    let mut fork = Device::new("vessel-01", 1);
    for r in &d.records[..3] {
        fork.records.push(r.clone());
    }
    let forked = fork.flag(99.0);
    assert_ne!(forked.hash, d.records[3].hash);
    let (status, v) = post_frame(&s, &d.id, frame_of(&forked, &d.key)).await;
    assert_eq!(
        (status, code(&v)),
        (StatusCode::CONFLICT, "equivocation"),
        "{v}"
    );
    assert_eq!(v["error"]["sequence"], 3);
    // The frame is kept as evidence; its flag is not queued.
    assert_eq!(
        stored_keys(&s, "flagframes/").await,
        [layout::flag_frame(&d.id, 3, &forked.hash)]
    );
    s.outbox.run_once().await.unwrap();
    assert!(s.sink.took().iter().all(|e| !e.provisional));
    assert!(metrics(&s).await.contains("eds_equivocations_total 1"));
}

// ---- beacons ----------------------------------------------------------------------------

fn beacon(record: &SignedRecord, alert: BeaconAlert) -> Vec<u8> {
    beacon_from_record(&record.record, &record.hash, alert)
        .encode()
        .to_vec()
}

#[tokio::test(flavor = "multi_thread")]
async fn beacons_are_stored_and_authenticated_by_the_stored_record() {
    let d = device_with_flag("vessel-01", 1);
    let s = service(&[d.registry_entry("active")]);
    push(&s, &d, 0..3).await;
    let body = [
        beacon(&d.records[2], BeaconAlert::Heartbeat),
        beacon(&d.records[3], BeaconAlert::Flag),
    ]
    .concat();
    let (status, v) = call(&s.app, "POST", "/v1/beacons", body.clone()).await;
    assert_eq!(status, StatusCode::OK, "{v}");
    assert_eq!(
        v,
        json!({"results": [
            {"device_id": "vessel-01", "sequence": 2, "alert": "heartbeat", "status": "stored", "authenticated": true},
            {"device_id": "vessel-01", "sequence": 3, "alert": "flag", "status": "stored", "authenticated": false},
        ]})
    );
    assert_eq!(
        stored_keys(&s, &layout::beacons_prefix(&d.id)).await,
        [layout::beacon(&d.id, 2), layout::beacon(&d.id, 3)]
    );

    // The flag record arrives: the beacon that announced it is now authenticated.
    push(&s, &d, 3..4).await;
    let (status, v) = call(&s.app, "GET", "/v1/devices/vessel-01/beacons", vec![]).await;
    assert_eq!(status, StatusCode::OK, "{v}");
    let listed = v["beacons"].as_array().unwrap();
    assert_eq!(listed.len(), 2);
    assert_eq!(
        listed[1],
        json!({
            "sequence": 3,
            "device_tag": hex::encode(eds_shared::frames::device_tag(&d.records[3].record.body.device_id)),
            "head_hash_prefix": hex::encode(&d.records[3].hash[..8]),
            "alert": "flag",
            "deviation_mm": 32,
            "timestamp_s": 1_765_000_003u32,
            "authenticated": true,
            "mismatch": false,
        })
    );
    let (_, v) = call(
        &s.app,
        "GET",
        "/v1/devices/vessel-01/beacons?from=3",
        vec![],
    )
    .await;
    assert_eq!(v["beacons"].as_array().unwrap().len(), 1);
    let (_, v) = call(
        &s.app,
        "GET",
        "/v1/devices/vessel-01/beacons?limit=1",
        vec![],
    )
    .await;
    assert_eq!(v["beacons"][0]["sequence"], 2);

    // Re-sent: duplicates, the first copy is kept.
    let (_, v) = call(&s.app, "POST", "/v1/beacons", body).await;
    assert_eq!(v["results"][1]["status"], "duplicate");
    assert_eq!(v["results"][1]["authenticated"], true);
    let m = metrics(&s).await;
    assert!(m.contains("eds_beacons_total{status=\"stored\"} 2"), "{m}");
    assert!(m.contains("eds_beacons_authenticated_total 3"), "{m}");
}

/// Beacons are unauthenticated writes: past the hourly quota of a device, the ones no stored
/// record authenticates are answered `over_quota` and not stored; authenticated ones still are.
#[tokio::test(flavor = "multi_thread")]
async fn unauthenticated_beacons_past_the_hourly_quota_are_not_stored() {
    let mut d = device_with_flag("vessel-02", 6);
    d.append(RecordKind::Sweep, &[], b"");
    d.append(RecordKind::Sweep, &[], b"");
    let s = service_with(&[d.registry_entry("active")], 2);
    push(&s, &d, 0..2).await;
    let body: Vec<u8> = [
        beacon(&d.records[1], BeaconAlert::Heartbeat),
        beacon(&d.records[3], BeaconAlert::Heartbeat),
        beacon(&d.records[4], BeaconAlert::Heartbeat),
        beacon(&d.records[5], BeaconAlert::Heartbeat),
    ]
    .concat();
    let (status, v) = call(&s.app, "POST", "/v1/beacons", body).await;
    assert_eq!(status, StatusCode::OK, "{v}");
    let statuses: Vec<&str> = v["results"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["status"].as_str().unwrap())
        .collect();
    assert_eq!(
        statuses,
        ["stored", "stored", "stored", "over_quota"],
        "{v}"
    );
    assert_eq!(v["results"][0]["authenticated"], true);
    assert_eq!(
        stored_keys(&s, &layout::beacons_prefix(&d.id)).await,
        [
            layout::beacon(&d.id, 1),
            layout::beacon(&d.id, 3),
            layout::beacon(&d.id, 4)
        ]
    );
    assert!(metrics(&s).await.contains("eds_beacons_over_quota_total 1"));
}

#[tokio::test(flavor = "multi_thread")]
async fn beacon_contradicted_by_a_stored_record_is_refused_and_not_stored() {
    let d = device_with_flag("vessel-01", 1);
    let s = service(&[d.registry_entry("active")]);
    push(&s, &d, 0..4).await;
    let good = beacon(&d.records[1], BeaconAlert::Heartbeat);
    let mut forged =
        beacon_from_record(&d.records[3].record, &d.records[3].hash, BeaconAlert::Flag);
    forged.head_hash_prefix[0] ^= 0xff;
    let (status, v) = call(
        &s.app,
        "POST",
        "/v1/beacons",
        [good, forged.encode().to_vec()].concat(),
    )
    .await;
    assert_eq!(
        (status, code(&v)),
        (StatusCode::CONFLICT, "beacon_mismatch"),
        "{v}"
    );
    assert_eq!(
        (v["error"]["index"].clone(), v["error"]["sequence"].clone()),
        (json!(1), json!(3))
    );
    assert!(stored_keys(&s, "beacons/").await.is_empty());
}

#[tokio::test(flavor = "multi_thread")]
async fn beacon_rejections_have_stable_codes_and_write_nothing() {
    let d = device_with_flag("vessel-01", 1);
    let s = service(&[d.registry_entry("active")]);
    let good = beacon(&d.records[3], BeaconAlert::Flag);
    let stranger = device_with_flag("stranger-9", 9);
    let mut reserved_alert = good.clone();
    reserved_alert[19] = 4;
    let mut bad_type = good.clone();
    bad_type[0] = 0x21;
    let cases: Vec<(Vec<u8>, StatusCode, &str, Option<u64>)> = vec![
        (
            [
                good.clone(),
                beacon(&stranger.records[3], BeaconAlert::Flag),
            ]
            .concat(),
            StatusCode::NOT_FOUND,
            "unknown_device_tag",
            Some(1),
        ),
        (
            [good.clone(), good[..BEACON_LEN - 1].to_vec()].concat(),
            StatusCode::BAD_REQUEST,
            "truncated",
            Some(1),
        ),
        (vec![], StatusCode::BAD_REQUEST, "truncated", Some(0)),
        (
            reserved_alert,
            StatusCode::BAD_REQUEST,
            "malformed",
            Some(0),
        ),
        (bad_type, StatusCode::BAD_REQUEST, "malformed", Some(0)),
        (
            good.repeat(200),
            StatusCode::PAYLOAD_TOO_LARGE,
            "body_too_large",
            None,
        ),
    ];
    for (body, want_status, want_code, index) in cases {
        let (status, v) = call(&s.app, "POST", "/v1/beacons", body).await;
        assert_eq!((status, code(&v)), (want_status, want_code), "{v}");
        assert_eq!(v["error"]["index"].as_u64(), index, "{v}");
    }
    assert!(stored_keys(&s, "beacons/").await.is_empty());
    let (status, v) = call(&s.app, "GET", "/v1/devices/nobody/beacons", vec![]).await;
    assert_eq!(
        (status, code(&v)),
        (StatusCode::NOT_FOUND, "unknown_device")
    );
    let m = metrics(&s).await;
    assert!(
        m.contains("eds_beacons_rejected_total{code=\"unknown_device_tag\"} 1"),
        "{m}"
    );
    // The flag frame decoder refuses a beacon and the reverse.
    assert!(FlagFrame::decode(&good).is_err());
    assert!(Beacon::decode(&frame_of(&d.records[3], &d.key)).is_err());
}
