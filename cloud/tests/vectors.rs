//! The golden vectors (tests/vectors/) through the ingest: for every case whose verdict is about
//! the chain itself (not blobs, bundle files or the checkpoint, which ingest does not see in a
//! record batch), posting the case's records.bin answers what `eds-verify` answers — accepted
//! when valid, refused with the same reason code at the same record otherwise. The crafted
//! signature cases (`sig_*`) make this the cross-check that the cloud and the regulator apply one
//! signature rule.

mod support;

use std::path::PathBuf;

use axum::body::Body;
use axum::http::{Request, StatusCode};
use eds_cloud::config::{DeviceConfig, DeviceKey};
use http_body_util::BodyExt;
use support::*;
use tower::ServiceExt;

/// Codes that a record batch can produce exactly as a bundle verifier does. Left out:
/// `sequence_regression` (ingest acknowledges a re-sent record as a duplicate), blob, checkpoint
/// and bundle-file codes.
const CHAIN_CODES: &[&str] = &[
    "bad_signature",
    "unknown_key",
    "revoked_key",
    "wrong_genesis",
    "prev_hash_mismatch",
    "sequence_gap",
    "timestamp_regression",
    "device_mismatch",
    "equivocation",
    "malformed",
    "truncated",
    "trailing_bytes",
];

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn ingest_answers_every_chain_vector_like_eds_verify() {
    let root = PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../tests/vectors"));
    let mut checked = Vec::new();
    for entry in std::fs::read_dir(&root).unwrap() {
        let dir = entry.unwrap().path();
        let case: serde_json::Value =
            serde_json::from_slice(&std::fs::read(dir.join("case.json")).unwrap()).unwrap();
        let name = dir.file_name().unwrap().to_string_lossy().to_string();
        let code = case["code"].as_str();
        // The API checks the framing of the whole body before any record (api.md, records
        // step 1), so a bad signature before a cut frame is reported as the cut.
        if name == "bad_signature_then_truncated"
            || case["trusted_keys_file"].as_bool() == Some(true)
            || code.is_some_and(|c| !CHAIN_CODES.contains(&c))
        {
            continue;
        }
        let Ok(records) = std::fs::read(dir.join("bundle/records.bin")) else {
            continue;
        };
        let keys = case["pubkeys"]
            .as_array()
            .unwrap()
            .iter()
            .map(|k| DeviceKey {
                public_key: k.as_str().unwrap().into(),
                status: "active".into(),
            })
            .collect();
        let tmp = tempfile::tempdir().unwrap();
        let gate = local_gate(
            tmp.path(),
            &[DeviceConfig {
                id: "vessel-01".into(),
                keys,
                client_cert_sha256: Vec::new(),
            }],
        );
        let app = router(gate);
        let req = Request::builder()
            .method("POST")
            .uri("/v1/devices/vessel-01/records")
            .header("content-type", "application/vnd.edgesentry.records")
            .body(Body::from(records))
            .unwrap();
        let resp = app.clone().oneshot(req).await.unwrap();
        let status = resp.status();
        let body = resp.into_body().collect().await.unwrap().to_bytes();
        let v: serde_json::Value = serde_json::from_slice(&body).unwrap();
        match code {
            None => assert_eq!(status, StatusCode::OK, "{name}: {v}"),
            Some(code) => {
                assert_eq!(v["error"]["code"].as_str(), Some(code), "{name}: {v}");
                if let Some(i) = case["index"].as_u64() {
                    assert_eq!(v["error"]["index"].as_u64(), Some(i), "{name}: {v}");
                }
                if let Some(s) = case["sequence"].as_u64() {
                    assert_eq!(v["error"]["sequence"].as_u64(), Some(s), "{name}: {v}");
                }
            }
        }
        checked.push(name);
    }
    for must in [
        "valid",
        "sig_identity_r",
        "sig_identity_r_single",
        "sig_small_order_r",
        "sig_non_canonical_r",
        "sig_torsioned_r_valid",
        "sig_torsioned_r_then_bad",
        "sig_rotation_mixed_order_key",
        "non_reduced_s",
    ] {
        assert!(checked.iter().any(|c| c == must), "{must} was not checked");
    }
}
