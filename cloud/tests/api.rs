//! The ingest API end to end in process (axum `oneshot`) over a local WORM store: the happy
//! path, idempotent re-sends, every kind of rejection (with its status and stable code, and
//! nothing written), resumable blobs, receipts, bundle export and restart.

mod support;

use axum::body::Body;
use axum::http::{Request, StatusCode};
use eds_proto::record::RecordKind;
use eds_shared::keys::{KeyStatus, TrustedKeys};
use http_body_util::BodyExt;
use support::*;
use tower::ServiceExt;

async fn call(app: &axum::Router, method: &str, uri: &str, body: Vec<u8>) -> (StatusCode, Vec<u8>) {
    let req = Request::builder()
        .method(method)
        .uri(uri)
        .body(Body::from(body))
        .unwrap();
    let resp = app.clone().oneshot(req).await.unwrap();
    let status = resp.status();
    let bytes = resp
        .into_body()
        .collect()
        .await
        .unwrap()
        .to_bytes()
        .to_vec();
    (status, bytes)
}

async fn json(
    app: &axum::Router,
    method: &str,
    uri: &str,
    body: Vec<u8>,
) -> (StatusCode, serde_json::Value) {
    let (s, b) = call(app, method, uri, body).await;
    let v = serde_json::from_slice(&b)
        .unwrap_or_else(|_| serde_json::json!({"raw": String::from_utf8_lossy(&b)}));
    (s, v)
}

/// `GET …/bundle` of `d`, unpacked and verified with `d`'s key: the report of a valid bundle.
async fn fetch_and_verify_bundle(
    app: &axum::Router,
    d: &Device,
) -> eds_shared::bundle::BundleReport {
    fetch_and_verify_bundle_with(app, d, &Default::default()).await
}

/// [`fetch_and_verify_bundle`], checked against later checkpoints too.
async fn fetch_and_verify_bundle_with(
    app: &axum::Router,
    d: &Device,
    opts: &eds_shared::bundle::VerifyOptions,
) -> eds_shared::bundle::BundleReport {
    let (s, tar) = call(app, "GET", &format!("/v1/devices/{}/bundle", d.id), vec![]).await;
    assert_eq!(s, StatusCode::OK);
    let out = tempfile::tempdir().unwrap();
    tar::Archive::new(tar.as_slice())
        .unpack(out.path())
        .unwrap();
    let mut trust = TrustedKeys::new();
    trust.insert(d.key.verifying_key(), KeyStatus::Active);
    let report =
        eds_shared::bundle::verify_bundle_with(&out.path().join("bundle"), &trust, opts).unwrap();
    assert!(report.valid, "{:?}", report.failure);
    report
}

fn err_code(v: &serde_json::Value) -> &str {
    v["error"]["code"].as_str().unwrap_or("<none>")
}

fn five_records() -> Device {
    let mut d = Device::new("robot-7", 7);
    d.append(RecordKind::MissionStart, &[], b"");
    d.append(
        RecordKind::Report,
        &[b"{\"compliant_pct\":99}", &vec![0xabu8; 150_000]],
        b"",
    );
    d.append(RecordKind::Sweep, &[], b"");
    d.flag(31.5);
    d.append(RecordKind::MissionEnd, &[], b"");
    d
}

async fn upload_blobs(app: &axum::Router, d: &Device, chunk: usize) -> u64 {
    let mut sent = 0u64;
    for b in &d.blobs {
        let h = hex::encode(eds_shared::sign::blob_hash(b));
        let (s, status) = json(app, "GET", &format!("/v1/blobs/{h}"), vec![]).await;
        assert_eq!(s, StatusCode::OK, "{status}");
        let mut off = 0;
        while off < b.len() {
            let end = (off + chunk).min(b.len());
            let (s, v) = json(
                app,
                "PUT",
                &format!("/v1/blobs/{h}/chunks/{off}"),
                b[off..end].to_vec(),
            )
            .await;
            assert_eq!(s, StatusCode::OK, "{v}");
            sent += (end - off) as u64;
            off = end;
        }
        let (_, status) = json(app, "GET", &format!("/v1/blobs/{h}"), vec![]).await;
        assert_eq!(status["complete"], true, "{status}");
    }
    sent
}

#[tokio::test(flavor = "multi_thread")]
async fn happy_path_duplicates_blobs_receipt_bundle_and_restart() {
    let dir = tempfile::tempdir().unwrap();
    let d = five_records();
    let gate = local_gate(dir.path(), &[d.registry_entry("active")]);
    let app = router(gate.clone());

    let (s, v) = json(&app, "GET", "/v1/devices/robot-7/head", vec![]).await;
    assert_eq!((s, err_code(&v)), (StatusCode::NOT_FOUND, "no_records"));

    let (s, v) = json(&app, "POST", "/v1/devices/robot-7/records", batch(&d, 0..3)).await;
    assert_eq!(s, StatusCode::OK, "{v}");
    assert_eq!(v["stored"], 3);
    let (s, v) = json(&app, "POST", "/v1/devices/robot-7/records", batch(&d, 1..5)).await;
    assert_eq!(s, StatusCode::OK, "{v}");
    assert_eq!(
        (v["stored"].as_u64(), v["duplicates"].as_u64()),
        (Some(2), Some(2))
    );
    assert_eq!(v["results"][0]["status"], "duplicate");
    assert_eq!(v["head"]["sequence"], 4);
    assert_eq!(v["head"]["record_hash"], hex::encode(d.records[4].hash));

    // Blobs: chunked upload, resumable (status says what is missing).
    let sent = upload_blobs(&app, &d, 40_000).await;
    assert_eq!(sent, d.blobs.iter().map(|b| b.len() as u64).sum::<u64>());

    // Receipt: the device checkpoint, countersigned by the cloud.
    let (s, v) = json(
        &app,
        "POST",
        "/v1/devices/robot-7/checkpoints",
        d.checkpoint(5).into_bytes(),
    )
    .await;
    assert_eq!(s, StatusCode::OK, "{v}");
    assert_eq!(v["size"], 5);
    let receipt_json = v.to_string();
    let witness = eds_shared::note_sig::NoteVerifier::new(
        v["cloud_name"].as_str().unwrap(),
        eds_shared::keys::parse_public_key(v["cloud_public_key"].as_str().unwrap()).unwrap(),
    )
    .unwrap();
    let receipt = v["checkpoint"].as_str().unwrap();
    assert!(receipt.contains("— edgesentry/cloud/test "), "{receipt}");
    let (s, text) = call(&app, "GET", "/v1/devices/robot-7/checkpoint", vec![]).await;
    assert_eq!(s, StatusCode::OK);
    assert_eq!(String::from_utf8(text).unwrap(), receipt);

    // Inclusion proof verifies against the checkpoint root.
    let (s, p) = json(&app, "GET", "/v1/devices/robot-7/proof?sequence=3", vec![]).await;
    assert_eq!(s, StatusCode::OK, "{p}");
    let h = |x: &serde_json::Value| -> [u8; 32] {
        hex::decode(x.as_str().unwrap())
            .unwrap()
            .try_into()
            .unwrap()
    };
    let proof: Vec<[u8; 32]> = p["proof"].as_array().unwrap().iter().map(h).collect();
    eds_shared::merkle::verify_inclusion(3, 5, &h(&p["leaf_hash"]), &proof, &h(&p["root"]))
        .unwrap();

    // Bundle export → eds-verify's library says valid with the device key.
    let report = fetch_and_verify_bundle(&app, &d).await;
    assert_eq!(report.records_verified, 5);
    // ... and is consistent with the receipt, given as the JSON answer, witnessed by the cloud
    // key (eds-verify --checkpoint receipt.json --witness-key NAME=HEX).
    let opts = eds_shared::bundle::VerifyOptions {
        later_checkpoints: vec![eds_shared::bundle::LaterCheckpoint::from_text(
            "receipt.json",
            &receipt_json,
        )
        .unwrap()],
        witnesses: vec![witness],
    };
    let report = fetch_and_verify_bundle_with(&app, &d, &opts).await;
    assert_eq!(report.later_checkpoint_sizes, vec![5]);

    // Restart: a new gate over the same store rebuilds the head from the store.
    let app2 = router(local_gate(dir.path(), &[d.registry_entry("active")]));
    let (s, v) = json(&app2, "GET", "/v1/devices/robot-7/head", vec![]).await;
    assert_eq!(s, StatusCode::OK);
    assert_eq!(v["sequence"], 4);
    let (_, m) = call(&app, "GET", "/metrics", vec![]).await;
    let m = String::from_utf8(m).unwrap();
    assert!(m.contains("eds_records_stored_total 5"), "{m}");
}

/// Every rejection: status, stable code, and nothing written.
#[tokio::test(flavor = "multi_thread")]
async fn rejections_have_stable_codes_and_write_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let mut d = five_records();
    let other = Device::new("robot-8", 8);
    let mut revoked = Device::new("robot-9", 9);
    revoked.append(RecordKind::Note, &[], b"");
    let gate = local_gate(
        dir.path(),
        &[
            d.registry_entry("active"),
            other.registry_entry("active"),
            revoked.registry_entry("revoked"),
        ],
    );
    let store = gate.store().clone();
    let app = router(gate);
    let post = |dev: &str| format!("/v1/devices/{dev}/records");

    let (s, v) = json(&app, "POST", &post("nobody"), batch(&d, 0..1)).await;
    assert_eq!((s, err_code(&v)), (StatusCode::NOT_FOUND, "unknown_device"));
    let mut cut = batch(&d, 0..2);
    cut.truncate(cut.len() - 5);
    let (s, v) = json(&app, "POST", &post("robot-7"), cut).await;
    assert_eq!((s, err_code(&v)), (StatusCode::BAD_REQUEST, "truncated"));
    assert_eq!(v["error"]["index"], 1);
    let (s, v) = json(&app, "POST", &post("robot-7"), b"not a stream".to_vec()).await;
    assert_eq!((s, err_code(&v)), (StatusCode::BAD_REQUEST, "malformed"));
    let (s, v) = json(&app, "POST", &post("robot-7"), stream_of([])).await;
    assert_eq!(
        (s, err_code(&v)),
        (StatusCode::UNPROCESSABLE_ENTITY, "empty_chain")
    );

    // A bad signature in the middle of a batch: the whole batch is refused.
    let mut bad = d.records[2].bytes.clone();
    let n = bad.len();
    bad[n - 1] ^= 1;
    let body = stream_of([d.records[0].bytes.as_slice(), &d.records[1].bytes, &bad]);
    let (s, v) = json(&app, "POST", &post("robot-7"), body).await;
    assert_eq!(
        (s, err_code(&v)),
        (StatusCode::UNPROCESSABLE_ENTITY, "bad_signature")
    );
    assert_eq!(
        (
            v["error"]["index"].as_u64(),
            v["error"]["sequence"].as_u64()
        ),
        (Some(2), Some(2))
    );
    assert!(
        store.list("records/", None, 10).await.unwrap().is_empty(),
        "nothing written"
    );

    let (s, v) = json(&app, "POST", &post("robot-7"), batch(&d, 1..2)).await;
    assert_eq!(
        (s, err_code(&v)),
        (StatusCode::UNPROCESSABLE_ENTITY, "wrong_genesis")
    );
    let (s, v) = json(&app, "POST", &post("robot-8"), batch(&d, 0..1)).await;
    assert_eq!(
        (s, err_code(&v)),
        (StatusCode::UNPROCESSABLE_ENTITY, "device_mismatch"),
        "{v}"
    );
    let mut forged = Device::new("robot-7", 66);
    forged.append(RecordKind::Note, &[], b"");
    let (s, v) = json(&app, "POST", &post("robot-7"), batch(&forged, 0..1)).await;
    assert_eq!(
        (s, err_code(&v)),
        (StatusCode::UNPROCESSABLE_ENTITY, "unknown_key")
    );
    let (s, v) = json(&app, "POST", &post("robot-9"), batch(&revoked, 0..1)).await;
    assert_eq!(
        (s, err_code(&v)),
        (StatusCode::UNPROCESSABLE_ENTITY, "revoked_key")
    );

    // Store 0..3, then a gap, a timestamp regression, an equivocation.
    let (s, _) = json(&app, "POST", &post("robot-7"), batch(&d, 0..3)).await;
    assert_eq!(s, StatusCode::OK);
    let (s, v) = json(&app, "POST", &post("robot-7"), batch(&d, 4..5)).await;
    assert_eq!(
        (s, err_code(&v)),
        (StatusCode::UNPROCESSABLE_ENTITY, "sequence_gap")
    );
    let mut late = d.next_body(RecordKind::Note, &[], b"");
    late.sequence = 3;
    late.prev_hash = d.records[2].hash;
    late.timestamp_ms = 1;
    let late = eds_shared::sign::sign_record(late, &d.key).unwrap();
    let (s, v) = json(
        &app,
        "POST",
        &post("robot-7"),
        stream_of([late.bytes.as_slice()]),
    )
    .await;
    assert_eq!(
        (s, err_code(&v)),
        (StatusCode::UNPROCESSABLE_ENTITY, "timestamp_regression")
    );

    let mut fork = d.records[1].record.body.clone();
    fork.sensor_serial = "SN-OTHER".into();
    let fork = eds_shared::sign::sign_record(fork, &d.key).unwrap();
    let (s, v) = json(
        &app,
        "POST",
        &post("robot-7"),
        stream_of([fork.bytes.as_slice()]),
    )
    .await;
    assert_eq!((s, err_code(&v)), (StatusCode::CONFLICT, "equivocation"));
    assert_eq!(v["error"]["sequence"], 1);
    let evidence = store
        .list("equivocations/robot-7/", None, 10)
        .await
        .unwrap();
    assert_eq!(evidence.len(), 1, "the refused record is kept as evidence");
    assert_eq!(
        store.get(&evidence[0]).await.unwrap().unwrap().as_ref(),
        fork.bytes.as_slice()
    );
    assert_eq!(
        store
            .get("records/robot-7/00000000000000000001")
            .await
            .unwrap()
            .unwrap()
            .as_ref(),
        d.records[1].bytes.as_slice()
    );
    let (_, m) = call(&app, "GET", "/metrics", vec![]).await;
    assert!(String::from_utf8(m)
        .unwrap()
        .contains("eds_equivocations_total 1"));

    // A forged equivocation (bad signature) is just a bad signature, not evidence.
    let mut forged_fork = fork.bytes.clone();
    let n = forged_fork.len();
    forged_fork[n - 3] ^= 1;
    let (s, v) = json(
        &app,
        "POST",
        &post("robot-7"),
        stream_of([forged_fork.as_slice()]),
    )
    .await;
    assert_eq!(
        (s, err_code(&v)),
        (StatusCode::UNPROCESSABLE_ENTITY, "bad_signature")
    );

    // Head unchanged by every rejection.
    let (_, v) = json(&app, "GET", "/v1/devices/robot-7/head", vec![]).await;
    assert_eq!(v["sequence"], 2);

    // Body limits.
    let big = vec![0u8; (1 << 20) + 10];
    let (s, v) = json(&app, "POST", &post("robot-7"), big).await;
    assert_eq!(
        (s, err_code(&v)),
        (StatusCode::PAYLOAD_TOO_LARGE, "body_too_large")
    );
    let (s, v) = json(
        &app,
        "POST",
        "/v1/devices/robot-7/checkpoints",
        vec![b'a'; 70_000],
    )
    .await;
    assert_eq!(
        (s, err_code(&v)),
        (StatusCode::PAYLOAD_TOO_LARGE, "body_too_large")
    );
    // The extractors' own rejections carry the envelope too.
    let (s, v) = json(&app, "GET", "/v1/devices/robot-7/proof?sequence=x", vec![]).await;
    assert_eq!((s, err_code(&v)), (StatusCode::BAD_REQUEST, "bad_request"));
    assert!(
        v["error"]["message"].as_str().unwrap().contains("sequence"),
        "{v}"
    );
    let (s, v) = json(&app, "GET", "/v1/nothing-here", vec![]).await;
    assert_eq!((s, err_code(&v)), (StatusCode::NOT_FOUND, "no_such_route"));
    let (s, v) = json(&app, "DELETE", "/v1/devices/robot-7/head", vec![]).await;
    assert_eq!(
        (s, err_code(&v)),
        (StatusCode::METHOD_NOT_ALLOWED, "method_not_allowed")
    );
    let (s, v) = json(
        &app,
        "POST",
        "/v1/devices/robot-7/checkpoints",
        vec![0xff, 0xfe, 0x00],
    )
    .await;
    assert_eq!((s, err_code(&v)), (StatusCode::BAD_REQUEST, "bad_request"));

    // A record referencing a blob above the server's limit is refused before it is stored.
    let mut huge = Device::new("robot-8", 8);
    huge.append(RecordKind::Report, &[&vec![1u8; (1 << 20) + 1]], b"");
    let (s, v) = json(&app, "POST", &post("robot-8"), batch(&huge, 0..1)).await;
    assert_eq!(
        (s, err_code(&v)),
        (StatusCode::PAYLOAD_TOO_LARGE, "blob_too_large")
    );
    assert!(store
        .list("records/robot-8/", None, 10)
        .await
        .unwrap()
        .is_empty());

    // Blobs: unreferenced, out of range, wrong content, bad hash.
    let stray = hex::encode([7u8; 32]);
    let (s, v) = json(
        &app,
        "PUT",
        &format!("/v1/blobs/{stray}/chunks/0"),
        b"x".to_vec(),
    )
    .await;
    assert_eq!(
        (s, err_code(&v)),
        (StatusCode::CONFLICT, "blob_not_referenced")
    );
    let (s, v) = json(&app, "GET", "/v1/blobs/zz", vec![]).await;
    assert_eq!(
        (s, err_code(&v)),
        (StatusCode::UNPROCESSABLE_ENTITY, "invalid_hash")
    );
    let h = hex::encode(eds_shared::sign::blob_hash(&d.blobs[0]));
    let (s, v) = json(
        &app,
        "PUT",
        &format!("/v1/blobs/{h}/chunks/5"),
        vec![0u8; 100],
    )
    .await;
    assert_eq!(
        (s, err_code(&v)),
        (StatusCode::UNPROCESSABLE_ENTITY, "chunk_out_of_range")
    );
    let wrong = vec![b'?'; d.blobs[0].len()];
    let (s, v) = json(&app, "PUT", &format!("/v1/blobs/{h}/chunks/0"), wrong).await;
    assert_eq!(
        (s, err_code(&v)),
        (StatusCode::UNPROCESSABLE_ENTITY, "blob_hash_mismatch")
    );
    let (s, v) = json(&app, "GET", &format!("/v1/blobs/{h}/content"), vec![]).await;
    assert_eq!((s, err_code(&v)), (StatusCode::NOT_FOUND, "no_such_blob"));
    let (s, v) = json(&app, "GET", &format!("/v1/blobs/{h}"), vec![]).await;
    assert_eq!((s, v["complete"].as_bool()), (StatusCode::OK, Some(false)));

    // Checkpoints: ahead of the stored records, wrong root, wrong signer.
    let (s, v) = json(
        &app,
        "POST",
        "/v1/devices/robot-7/checkpoints",
        d.checkpoint(5).into_bytes(),
    )
    .await;
    assert_eq!((s, err_code(&v)), (StatusCode::CONFLICT, "records_missing"));
    let mut alt = five_records();
    alt.records.truncate(2);
    alt.append(RecordKind::Note, &[], b"another history");
    let (s, v) = json(
        &app,
        "POST",
        "/v1/devices/robot-7/checkpoints",
        alt.checkpoint(3).into_bytes(),
    )
    .await;
    // A checkpoint the device signed over another history: equivocation, kept as evidence.
    assert_eq!((s, err_code(&v)), (StatusCode::CONFLICT, "equivocation"));
    let (s, v) = json(
        &app,
        "POST",
        "/v1/devices/robot-7/checkpoints",
        forged.checkpoint(1).into_bytes(),
    )
    .await;
    assert_eq!(
        (s, err_code(&v)),
        (StatusCode::UNPROCESSABLE_ENTITY, "checkpoint_invalid")
    );
    let (s, v) = json(&app, "GET", "/v1/devices/robot-7/proof?sequence=99", vec![]).await;
    assert_eq!((s, err_code(&v)), (StatusCode::NOT_FOUND, "no_such_record"));
    d.records.truncate(3);
}

/// Two replicas over one store: a replica whose cached state is stale accepts the next records
/// after re-reading the store; a fork inside one batch keeps both versions as evidence; a
/// re-sent checkpoint (or the receipt itself) gets the stored receipt back.
#[tokio::test(flavor = "multi_thread")]
async fn replicas_share_the_store_and_receipts_are_idempotent() {
    let dir = tempfile::tempdir().unwrap();
    let d = five_records();
    let a = router(local_gate(dir.path(), &[d.registry_entry("active")]));
    let b = router(local_gate(dir.path(), &[d.registry_entry("active")]));
    let post = "/v1/devices/robot-7/records";
    let (s, _) = json(&b, "POST", post, batch(&d, 0..1)).await;
    assert_eq!(s, StatusCode::OK);
    let (s, _) = json(&a, "POST", post, batch(&d, 0..3)).await;
    assert_eq!(s, StatusCode::OK);
    // b still believes the head is 0; the next batch continues a's head.
    let (s, v) = json(&b, "POST", post, batch(&d, 3..5)).await;
    assert_eq!(s, StatusCode::OK, "{v}");
    assert_eq!(v["head"]["sequence"], 4);

    let (s, r1) = json(
        &a,
        "POST",
        "/v1/devices/robot-7/checkpoints",
        d.checkpoint(5).into_bytes(),
    )
    .await;
    assert_eq!(s, StatusCode::OK, "{r1}");
    let (s, r2) = json(
        &b,
        "POST",
        "/v1/devices/robot-7/checkpoints",
        d.checkpoint(5).into_bytes(),
    )
    .await;
    assert_eq!(s, StatusCode::OK, "{r2}");
    assert_eq!(r1["checkpoint"], r2["checkpoint"]);
    let receipt = r1["checkpoint"].as_str().unwrap().as_bytes().to_vec();
    let (s, r3) = json(&a, "POST", "/v1/devices/robot-7/checkpoints", receipt).await;
    assert_eq!(s, StatusCode::OK, "{r3}");
    assert_eq!(r3["checkpoint"], r1["checkpoint"]);

    // A fork inside one batch on a fresh device: both versions are kept.
    let dir2 = tempfile::tempdir().unwrap();
    let mut e = Device::new("robot-7", 7);
    let first = e.append(RecordKind::Note, &[], b"one");
    let mut other = first.record.body.clone();
    other.payload = b"two".to_vec();
    let second = eds_shared::sign::sign_record(other, &e.key).unwrap();
    let gate = local_gate(dir2.path(), &[e.registry_entry("active")]);
    let store = gate.store().clone();
    let app = router(gate);
    let (s, v) = json(
        &app,
        "POST",
        post,
        stream_of([first.bytes.as_slice(), second.bytes.as_slice()]),
    )
    .await;
    assert_eq!((s, err_code(&v)), (StatusCode::CONFLICT, "equivocation"));
    assert_eq!(
        store
            .list("equivocations/robot-7/", None, 10)
            .await
            .unwrap()
            .len(),
        2
    );
    assert!(store.list("records/", None, 10).await.unwrap().is_empty());
}

/// The store is the source of truth for reads too: a replica that loaded a device's state
/// before another replica stored records serves the new head, proof, bundle and receipt; a
/// checkpoint for a device with nothing stored is `records_missing`.
#[tokio::test(flavor = "multi_thread")]
async fn a_stale_replica_reads_what_another_stored() {
    let dir = tempfile::tempdir().unwrap();
    let d = five_records();
    let a = router(local_gate(dir.path(), &[d.registry_entry("active")]));
    let b = router(local_gate(dir.path(), &[d.registry_entry("active")]));
    let (s, v) = json(
        &b,
        "POST",
        "/v1/devices/robot-7/checkpoints",
        d.checkpoint(2).into_bytes(),
    )
    .await;
    assert_eq!((s, err_code(&v)), (StatusCode::CONFLICT, "records_missing"));
    let (s, _) = json(&b, "GET", "/v1/devices/robot-7/head", vec![]).await;
    assert_eq!(s, StatusCode::NOT_FOUND);
    let (s, v) = json(&a, "POST", "/v1/devices/robot-7/records", batch(&d, 0..5)).await;
    assert_eq!(s, StatusCode::OK, "{v}");
    upload_blobs(&a, &d, 40_000).await;

    let (s, v) = json(&b, "GET", "/v1/devices/robot-7/head", vec![]).await;
    assert_eq!((s, v["records"].as_u64()), (StatusCode::OK, Some(5)), "{v}");
    let (s, v) = json(&b, "GET", "/v1/devices/robot-7/proof?sequence=4", vec![]).await;
    assert_eq!(
        (s, v["tree_size"].as_u64()),
        (StatusCode::OK, Some(5)),
        "{v}"
    );
    let (s, v) = json(
        &b,
        "POST",
        "/v1/devices/robot-7/checkpoints",
        d.checkpoint(5).into_bytes(),
    )
    .await;
    assert_eq!(s, StatusCode::OK, "{v}");
    let report = fetch_and_verify_bundle(&b, &d).await;
    assert_eq!(
        (report.records_verified, report.checkpoint_size),
        (5, Some(5))
    );
}

/// A blob whose chunks all arrived but that was never joined (the replica died between its
/// last chunk and the join) is completed by the next status request, on any replica; chunks
/// deleted by a concurrent join are not mistaken for bad content.
#[tokio::test(flavor = "multi_thread")]
async fn an_upload_left_unjoined_is_completed_by_the_next_status_request() {
    let dir = tempfile::tempdir().unwrap();
    let d = five_records();
    let gate = local_gate(dir.path(), &[d.registry_entry("active")]);
    let store = gate.store().clone();
    let app = router(gate);
    let (s, _) = json(&app, "POST", "/v1/devices/robot-7/records", batch(&d, 0..5)).await;
    assert_eq!(s, StatusCode::OK);
    let blob = d.blobs.iter().max_by_key(|b| b.len()).unwrap();
    let hash = eds_shared::sign::blob_hash(blob);
    // Every chunk stored as the chunk route stores them, but no join ran.
    for (i, part) in blob.chunks(40_000).enumerate() {
        let off = (i * 40_000) as u64;
        store
            .put_if_absent(
                &eds_cloud::layout::upload_chunk(
                    &hash,
                    off,
                    part.len() as u64,
                    &eds_shared::sign::blob_hash(part),
                ),
                bytes::Bytes::copy_from_slice(part),
                eds_cloud::store::ObjectClass::State,
            )
            .await
            .unwrap();
    }
    let h = hex::encode(hash);
    let other = router(local_gate(dir.path(), &[d.registry_entry("active")]));
    let (s, v) = json(&other, "GET", &format!("/v1/blobs/{h}"), vec![]).await;
    assert_eq!(
        (s, v["complete"].as_bool()),
        (StatusCode::OK, Some(true)),
        "{v}"
    );
    let (s, content) = call(&app, "GET", &format!("/v1/blobs/{h}/content"), vec![]).await;
    assert_eq!(s, StatusCode::OK);
    assert_eq!(&content, blob);
    assert!(store
        .list(&eds_cloud::layout::upload_prefix(&hash), None, 10)
        .await
        .unwrap()
        .is_empty());
}

/// Receipts name the cloud key that actually countersigned them: a note countersigned under
/// an earlier cloud key is served with that key when it is listed in `cloud_previous_keys`,
/// and refused as unverifiable when it is not.
#[tokio::test(flavor = "multi_thread")]
async fn a_receipt_names_the_key_that_countersigned_it() {
    let dir = tempfile::tempdir().unwrap();
    let d = five_records();
    let old = router(local_gate(dir.path(), &[d.registry_entry("active")]));
    let (s, _) = json(&old, "POST", "/v1/devices/robot-7/records", batch(&d, 0..5)).await;
    assert_eq!(s, StatusCode::OK);
    let (s, r) = json(
        &old,
        "POST",
        "/v1/devices/robot-7/checkpoints",
        d.checkpoint(5).into_bytes(),
    )
    .await;
    assert_eq!(s, StatusCode::OK, "{r}");
    let old_key = ed25519_dalek::SigningKey::from_bytes(&[0xc1; 32]).verifying_key();
    assert_eq!(r["cloud_public_key"], hex::encode(old_key.as_bytes()));

    let rotated = |previous: Vec<ed25519_dalek::VerifyingKey>| {
        let store: std::sync::Arc<dyn eds_cloud::store::ObjectStore> =
            std::sync::Arc::new(eds_cloud::store::local::LocalStore::open(dir.path()).unwrap());
        router(std::sync::Arc::new(
            eds_cloud::gate::Gate::new(
                store,
                eds_cloud::registry::Registry::from_devices(&[d.registry_entry("active")]).unwrap(),
                ed25519_dalek::SigningKey::from_bytes(&[0xc2; 32]),
                "edgesentry/cloud/test".into(),
                None,
                std::sync::Arc::new(eds_cloud::metrics::Metrics::default()),
            )
            .with_cloud_previous_keys(previous),
        ))
    };
    let (s, v) = json(
        &rotated(vec![]),
        "POST",
        "/v1/devices/robot-7/checkpoints",
        d.checkpoint(5).into_bytes(),
    )
    .await;
    assert_eq!(
        (s, err_code(&v)),
        (
            StatusCode::INTERNAL_SERVER_ERROR,
            "stored_receipt_unverifiable"
        )
    );
    let (s, v) = json(
        &rotated(vec![old_key]),
        "POST",
        "/v1/devices/robot-7/checkpoints",
        d.checkpoint(5).into_bytes(),
    )
    .await;
    assert_eq!(s, StatusCode::OK, "{v}");
    assert_eq!(v["cloud_public_key"], hex::encode(old_key.as_bytes()));
    assert_eq!(v["checkpoint"], r["checkpoint"]);
}

/// With no flag sink configured, a stored flag still waits in the durable outbox.
#[tokio::test(flavor = "multi_thread")]
async fn a_flag_stored_without_any_sink_waits_in_the_outbox() {
    let dir = tempfile::tempdir().unwrap();
    let mut d = Device::new("robot-7", 7);
    d.flag(22.0);
    let config = eds_cloud::config::Config::parse(&format!(
        "cloud_key = {:?}\n[store]\nkind = \"local\"\ndir = {:?}\n[[devices]]\nid = \"robot-7\"\nkeys = [{{ public_key = \"{}\", status = \"active\" }}]\n",
        dir.path().join("cloud.key").display().to_string(),
        dir.path().join("store").display().to_string(),
        d.pubkey_hex()
    ))
    .unwrap();
    let service = eds_cloud::server::build(&config).await.unwrap();
    let store = service.state.gate.store().clone();
    let app = eds_cloud::api::app(service.state);
    let (s, v) = json(&app, "POST", "/v1/devices/robot-7/records", batch(&d, 0..1)).await;
    assert_eq!(s, StatusCode::OK, "{v}");
    let key = eds_cloud::layout::outbox(&d.records[0].hash);
    assert!(store.get(&key).await.unwrap().is_some(), "{key} missing");
    // A publisher pass without sinks keeps it.
    service.outbox.run_once().await.unwrap();
    assert!(store.get(&key).await.unwrap().is_some(), "{key} dropped");
}

/// A chunk cut in the middle (the client's link dropped) is kept as far as it arrived, so the
/// retry sends only the rest; a chunk above the limit is `413 body_too_large`. Over a real
/// socket: the cut needs a connection to break.
#[tokio::test(flavor = "multi_thread")]
async fn a_cut_chunk_keeps_what_arrived() {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let dir = tempfile::tempdir().unwrap();
    let d = five_records();
    let gate = local_gate(dir.path(), &[d.registry_entry("active")]);
    let app = router(gate);
    let (s, _) = json(&app, "POST", "/v1/devices/robot-7/records", batch(&d, 0..5)).await;
    assert_eq!(s, StatusCode::OK);
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    tokio::spawn(async move { axum::serve(listener, app.clone()).await.unwrap() });
    let blob = d.blobs.iter().max_by_key(|b| b.len()).unwrap();
    let h = hex::encode(eds_shared::sign::blob_hash(blob));

    // Announce 40,000 bytes, send 30,000, then close the connection.
    let mut conn = tokio::net::TcpStream::connect(addr).await.unwrap();
    let head = format!(
        "PUT /v1/blobs/{h}/chunks/0 HTTP/1.1\r\nhost: x\r\ncontent-type: application/octet-stream\r\ncontent-length: 40000\r\n\r\n"
    );
    conn.write_all(head.as_bytes()).await.unwrap();
    conn.write_all(&blob[..30_000]).await.unwrap();
    conn.flush().await.unwrap();
    tokio::time::sleep(std::time::Duration::from_millis(200)).await;
    drop(conn); // closes before the announced length: the body ends early

    let status = |h: String| async move {
        let mut c = tokio::net::TcpStream::connect(addr).await.unwrap();
        c.write_all(
            format!("GET /v1/blobs/{h} HTTP/1.1\r\nhost: x\r\nconnection: close\r\n\r\n")
                .as_bytes(),
        )
        .await
        .unwrap();
        let mut out = String::new();
        c.read_to_string(&mut out).await.unwrap();
        let body = out.split("\r\n\r\n").nth(1).unwrap_or_default().to_owned();
        serde_json::from_str::<serde_json::Value>(&body).unwrap()
    };
    let mut v = serde_json::Value::Null;
    for _ in 0..50 {
        v = status(h.clone()).await;
        if v["received"] != serde_json::json!([]) {
            break;
        }
        tokio::time::sleep(std::time::Duration::from_millis(50)).await;
    }
    assert_eq!(v["received"], serde_json::json!([[0, 30_000]]), "{v}");

    // The rest (in chunks under the limit) completes the blob.
    let again = router(local_gate(dir.path(), &[d.registry_entry("active")]));
    let mut v = serde_json::Value::Null;
    for off in (30_000..blob.len()).step_by(60_000) {
        let end = (off + 60_000).min(blob.len());
        let (s, answer) = json(
            &again,
            "PUT",
            &format!("/v1/blobs/{h}/chunks/{off}"),
            blob[off..end].to_vec(),
        )
        .await;
        assert_eq!(s, StatusCode::OK, "{answer}");
        v = answer;
    }
    assert_eq!(v["complete"], true, "{v}");

    // Above the chunk limit (64 KiB in these tests).
    let (s, v) = json(
        &router(local_gate(dir.path(), &[d.registry_entry("active")])),
        "PUT",
        &format!("/v1/blobs/{h}/chunks/0"),
        vec![0u8; 70_000],
    )
    .await;
    assert_eq!(
        (s, v["error"]["code"].as_str()),
        (StatusCode::PAYLOAD_TOO_LARGE, Some("body_too_large")),
        "{v}"
    );
}

/// #10: a record stored by a replica killed before its side effects (its blob references) gets
/// them from the next replica that loads the device, or from a blob call for one of them, so
/// the upload is accepted although the device never re-sends the record.
#[tokio::test(flavor = "multi_thread")]
async fn side_effects_of_a_record_stored_by_a_killed_replica_are_re_established() {
    let dir = tempfile::tempdir().unwrap();
    let d = five_records();
    let gate = local_gate(dir.path(), &[d.registry_entry("active")]);
    let store = gate.store().clone();
    let app = router(gate);
    let (s, _) = json(&app, "POST", "/v1/devices/robot-7/records", batch(&d, 0..1)).await;
    assert_eq!(s, StatusCode::OK);
    // The killed replica wrote record 1 (which references two blobs), nothing after it.
    store
        .put_if_absent(
            &eds_cloud::layout::record("robot-7", 1),
            bytes::Bytes::copy_from_slice(&d.records[1].bytes),
            eds_cloud::store::ObjectClass::Evidence,
        )
        .await
        .unwrap();
    let h = hex::encode(eds_shared::sign::blob_hash(&d.blobs[1]));
    assert!(!store.exists(&format!("blobrefs/{h}")).await.unwrap());

    // A restarted replica, asked for the blob before anything else: it re-checks the tails.
    let restarted = router(local_gate(dir.path(), &[d.registry_entry("active")]));
    let (s, v) = json(&restarted, "GET", &format!("/v1/blobs/{h}"), vec![]).await;
    assert_eq!(
        (s, v["complete"].as_bool()),
        (StatusCode::OK, Some(false)),
        "{v}"
    );
    let markers = store
        .list(&eds_cloud::layout::effects_prefix("robot-7"), None, 10)
        .await
        .unwrap();
    assert_eq!(markers, vec![eds_cloud::layout::effects("robot-7", 2)]);

    // The device resumes after its head (record 1 is not sent again) and uploads the blobs.
    let (s, v) = json(&restarted, "GET", "/v1/devices/robot-7/head", vec![]).await;
    assert_eq!((s, v["records"].as_u64()), (StatusCode::OK, Some(2)), "{v}");
    let (s, v) = json(
        &restarted,
        "POST",
        "/v1/devices/robot-7/records",
        batch(&d, 2..5),
    )
    .await;
    assert_eq!(s, StatusCode::OK, "{v}");
    upload_blobs(&restarted, &d, 40_000).await;
    let markers = store
        .list(&eds_cloud::layout::effects_prefix("robot-7"), None, 10)
        .await
        .unwrap();
    assert_eq!(markers, vec![eds_cloud::layout::effects("robot-7", 5)]);
}
