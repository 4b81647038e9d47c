//! `S3Store` against a real moto server (started by `infra/services.sh`, see tests/common).
//!
//! moto is not AWS. Where it differs in a way that matters to WORM storage, the tests check
//! what the store controls (the request it sends, the headers the object carries) and say in a
//! comment what moto does. See DESIGN.md §6: moto lacks GetObjectRetention (so retention is read
//! with HEAD), accepts shortening a COMPLIANCE retention, does not verify checksums and never
//! answers 409 to racing conditional writes.

mod common;
mod support;

use std::collections::HashSet;
use std::sync::Arc;
use std::time::{SystemTime, UNIX_EPOCH};

use aws_sdk_s3::error::ProvideErrorMetadata;
use aws_sdk_s3::primitives::ByteStream;
use aws_sdk_s3::types::{ChecksumMode, ObjectLockMode};
use bytes::Bytes;
use eds_cloud::store::s3::{sha256_base64, S3Store};
use eds_cloud::store::{ObjectClass, ObjectStore, PutOutcome, StoreError};

fn now_secs() -> i64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .unwrap()
        .as_secs() as i64
}

async fn store(tag: &str) -> (S3Store, eds_cloud::config::S3Config) {
    let cfg = common::s3_config(tag);
    let s = S3Store::connect(&cfg)
        .await
        .unwrap_or_else(|e| panic!("connect to moto bucket {}: {e}", cfg.bucket));
    (s, cfg)
}

/// Versions (not delete markers) stored under exactly `key`, oldest last as S3 lists them.
async fn versions(raw: &aws_sdk_s3::Client, bucket: &str, key: &str) -> Vec<String> {
    let out = raw
        .list_object_versions()
        .bucket(bucket)
        .prefix(key)
        .send()
        .await
        .expect("ListObjectVersions");
    out.versions()
        .iter()
        .filter(|v| v.key() == Some(key))
        .map(|v| v.version_id().expect("versioned bucket").to_owned())
        .collect()
}

#[tokio::test(flavor = "multi_thread")]
async fn put_get_exists_and_list_with_pagination() {
    let (s, _cfg) = store("basic").await;
    assert_eq!(s.backend(), "s3");
    let k = "records/dev-1/00000000000000000001";
    assert!(!s.exists(k).await.unwrap());
    assert_eq!(s.get(k).await.unwrap(), None);
    let out = s
        .put_if_absent(k, Bytes::from_static(b"rec-1"), ObjectClass::Evidence)
        .await
        .unwrap();
    assert_eq!(out, PutOutcome::Created);
    assert!(s.exists(k).await.unwrap());
    assert_eq!(
        s.get(k).await.unwrap().unwrap(),
        Bytes::from_static(b"rec-1")
    );
    // An empty body is a valid object.
    let e = "blobs/00";
    s.put_if_absent(e, Bytes::new(), ObjectClass::Evidence)
        .await
        .unwrap();
    assert_eq!(s.get(e).await.unwrap().unwrap(), Bytes::new());
    assert!(matches!(
        s.get("../etc/passwd").await,
        Err(StoreError::InvalidKey(_))
    ));
    assert!(matches!(
        s.put_if_absent("records//x", Bytes::new(), ObjectClass::State)
            .await,
        Err(StoreError::InvalidKey(_))
    ));

    // More keys than one ListObjectsV2 page (1000), written concurrently.
    let n = 1205usize;
    let keys: Vec<String> = (0..n).map(|i| format!("uploads/ab/{i:020}")).collect();
    let s = Arc::new(s);
    let sem = Arc::new(tokio::sync::Semaphore::new(16));
    let mut tasks = tokio::task::JoinSet::new();
    for key in keys.clone() {
        let (s, sem) = (s.clone(), sem.clone());
        tasks.spawn(async move {
            let _permit = sem.acquire().await.unwrap();
            s.put_if_absent(&key, Bytes::from(key.clone()), ObjectClass::State)
                .await
        });
    }
    while let Some(r) = tasks.join_next().await {
        assert_eq!(r.unwrap().unwrap(), PutOutcome::Created);
    }
    // A sibling prefix that must not show up.
    s.put_if_absent("uploads/abc/0", Bytes::new(), ObjectClass::State)
        .await
        .unwrap();

    let all = s.list("uploads/ab/", None, 10_000).await.unwrap();
    assert_eq!(all, keys, "every key, ascending, across two pages");
    let first = s.list("uploads/ab/", None, 1100).await.unwrap();
    assert_eq!(first, keys[..1100]);
    let after = s.list("uploads/ab/", Some(&keys[1050]), 100).await.unwrap();
    assert_eq!(after, keys[1051..1151]);
    let tail = s
        .list("uploads/ab/", Some(&keys[999]), 10_000)
        .await
        .unwrap();
    assert_eq!(tail, keys[1000..]);
    assert!(s.list("uploads/ab/", None, 0).await.unwrap().is_empty());
    assert!(s.list("uploads/zz/", None, 10).await.unwrap().is_empty());
    assert_eq!(
        s.list("records/", None, 10).await.unwrap(),
        vec![k.to_string()]
    );
}

#[tokio::test(flavor = "multi_thread")]
async fn second_put_is_exists_and_first_content_stays() {
    let (s, cfg) = store("exists").await;
    let raw = common::raw_s3_client(&cfg).await;
    for (key, class) in [
        ("records/dev-1/00000000000000000007", ObjectClass::Evidence),
        ("outbox/0123abcd", ObjectClass::State),
    ] {
        let first = s
            .put_if_absent(key, Bytes::from_static(b"first"), class)
            .await
            .unwrap();
        assert_eq!(first, PutOutcome::Created);
        let second = s
            .put_if_absent(key, Bytes::from_static(b"second"), class)
            .await
            .unwrap();
        assert_eq!(second, PutOutcome::Exists, "{key}");
        let same = s
            .put_if_absent(key, Bytes::from_static(b"first"), class)
            .await
            .unwrap();
        assert_eq!(same, PutOutcome::Exists, "{key}");
        assert_eq!(
            s.get(key).await.unwrap().unwrap(),
            Bytes::from_static(b"first")
        );
        // The refused writes left no version behind.
        assert_eq!(versions(&raw, &cfg.bucket, key).await.len(), 1, "{key}");
    }
}

#[tokio::test(flavor = "multi_thread")]
async fn evidence_is_written_under_compliance_retention_with_a_checksum() {
    let (s, cfg) = store("lock").await;
    let raw = common::raw_s3_client(&cfg).await;
    let key = "checkpoints/dev-1/00000000000000000010";
    let body = Bytes::from_static(b"countersigned checkpoint");
    let before = now_secs();
    s.put_if_absent(key, body.clone(), ObjectClass::Evidence)
        .await
        .unwrap();
    let after = now_secs();

    // moto has no GetObjectRetention (it answers HTTP 500 InternalError); HEAD carries the
    // x-amz-object-lock-mode and x-amz-object-lock-retain-until-date headers.
    let head = raw
        .head_object()
        .bucket(&cfg.bucket)
        .key(key)
        .checksum_mode(ChecksumMode::Enabled)
        .send()
        .await
        .unwrap();
    assert_eq!(head.object_lock_mode(), Some(&ObjectLockMode::Compliance));
    let until = head
        .object_lock_retain_until_date()
        .expect("retain-until date")
        .secs();
    let day = 86_400 * i64::from(cfg.retention_days);
    assert!(
        until >= before + day - 2 && until <= after + day + 2,
        "retain-until {until} not now + {} days (now {before}..{after})",
        cfg.retention_days
    );
    // The checksum this store computed and sent is what the object carries. (moto stores the
    // header value without checking it against the body: see the test below.)
    assert_eq!(head.checksum_sha256(), Some(sha256_base64(&body).as_str()));

    // State objects carry no lock of their own (this bucket has no default retention).
    let state = "delivered/mqtt/0123abcd";
    s.put_if_absent(state, Bytes::from_static(b"1"), ObjectClass::State)
        .await
        .unwrap();
    let head = raw
        .head_object()
        .bucket(&cfg.bucket)
        .key(state)
        .send()
        .await
        .unwrap();
    assert_eq!(head.object_lock_mode(), None);
    assert_eq!(head.object_lock_retain_until_date(), None);
}

#[tokio::test(flavor = "multi_thread")]
async fn moto_does_not_verify_checksums() {
    // Documents a moto difference (AWS answers 400 BadDigest): a PUT whose
    // x-amz-checksum-sha256 does not match the body is accepted. So no test here can show that
    // the store's checksum protects anything; it only shows that the store sends the right one.
    let (_s, cfg) = store("cksum").await;
    let raw = common::raw_s3_client(&cfg).await;
    let r = raw
        .put_object()
        .bucket(&cfg.bucket)
        .key("outbox/ff")
        .checksum_sha256(sha256_base64(b"something else"))
        .body(ByteStream::from_static(b"body"))
        .send()
        .await;
    assert!(
        r.is_ok(),
        "moto now checks checksums ({r:?}): update DESIGN.md §6 and this test"
    );
}

#[tokio::test(flavor = "multi_thread")]
async fn deleting_a_locked_version_is_denied_and_it_stays_readable() {
    let (s, cfg) = store("del").await;
    let raw = common::raw_s3_client(&cfg).await;
    let key = "records/dev-1/00000000000000000003";
    s.put_if_absent(key, Bytes::from_static(b"evidence"), ObjectClass::Evidence)
        .await
        .unwrap();
    let vs = versions(&raw, &cfg.bucket, key).await;
    assert_eq!(vs.len(), 1);
    let err = raw
        .delete_object()
        .bucket(&cfg.bucket)
        .key(key)
        .version_id(&vs[0])
        .send()
        .await
        .expect_err("a COMPLIANCE-locked version must not be deletable");
    assert_eq!(err.code(), Some("AccessDenied"), "{err:?}");
    assert_eq!(
        s.get(key).await.unwrap().unwrap(),
        Bytes::from_static(b"evidence")
    );
    assert_eq!(versions(&raw, &cfg.bucket, key).await, vs);
    // Bypass headers do not apply to COMPLIANCE mode either.
    let err = raw
        .delete_object()
        .bucket(&cfg.bucket)
        .key(key)
        .version_id(&vs[0])
        .bypass_governance_retention(true)
        .send()
        .await
        .expect_err("bypass-governance does not unlock COMPLIANCE");
    assert_eq!(err.code(), Some("AccessDenied"), "{err:?}");
    assert!(s.exists(key).await.unwrap());
}

#[tokio::test(flavor = "multi_thread")]
async fn raw_overwrite_adds_a_version_and_the_locked_original_survives() {
    let (s, cfg) = store("overwrite").await;
    let raw = common::raw_s3_client(&cfg).await;
    let key = "records/dev-1/00000000000000000004";
    s.put_if_absent(key, Bytes::from_static(b"original"), ObjectClass::Evidence)
        .await
        .unwrap();
    let original = versions(&raw, &cfg.bucket, key).await.remove(0);

    // A PUT without If-None-Match, as a client that bypasses this store could send.
    let put = raw
        .put_object()
        .bucket(&cfg.bucket)
        .key(key)
        .body(ByteStream::from_static(b"forged"))
        .send()
        .await
        .expect("Object Lock does not stop a new version on a versioned bucket");
    let forged = put.version_id().expect("versioned bucket").to_owned();
    assert_ne!(forged, original);

    // What moto does here (the same as AWS documents for Object Lock): the PUT succeeds and
    // adds a second version that becomes the current one, so a plain GET returns the forged
    // bytes; the original version is neither replaced nor removed and is still readable by its
    // version id, still under COMPLIANCE. The store never sends such a PUT (every write has
    // If-None-Match: *) and reads evidence by its oldest version: `S3Store::get` returns the
    // original.
    let plain = raw
        .get_object()
        .bucket(&cfg.bucket)
        .key(key)
        .send()
        .await
        .unwrap();
    assert_eq!(
        plain.body.collect().await.unwrap().into_bytes(),
        Bytes::from_static(b"forged")
    );
    assert_eq!(
        s.get(key).await.unwrap().unwrap(),
        Bytes::from_static(b"original")
    );
    let vs = versions(&raw, &cfg.bucket, key).await;
    assert_eq!(vs.len(), 2);
    assert!(vs.contains(&original) && vs.contains(&forged));
    let old = raw
        .get_object()
        .bucket(&cfg.bucket)
        .key(key)
        .version_id(&original)
        .send()
        .await
        .unwrap();
    assert_eq!(old.object_lock_mode(), Some(&ObjectLockMode::Compliance));
    let old = old.body.collect().await.unwrap().into_bytes();
    assert_eq!(old, Bytes::from_static(b"original"));
    // The forged version carries no lock (no headers, no bucket default), the original does.
    let head = raw
        .head_object()
        .bucket(&cfg.bucket)
        .key(key)
        .version_id(&forged)
        .send()
        .await
        .unwrap();
    assert_eq!(head.object_lock_mode(), None);
    let err = raw
        .delete_object()
        .bucket(&cfg.bucket)
        .key(key)
        .version_id(&original)
        .send()
        .await
        .expect_err("the original is still locked");
    assert_eq!(err.code(), Some("AccessDenied"));
    // The store still refuses to write the key.
    let again = s
        .put_if_absent(key, Bytes::from_static(b"third"), ObjectClass::Evidence)
        .await
        .unwrap();
    assert_eq!(again, PutOutcome::Exists);
}

#[tokio::test(flavor = "multi_thread")]
async fn delete_state_refuses_evidence_and_deletes_state() {
    let (s, _cfg) = store("state").await;
    let evidence = [
        "records/dev-1/00000000000000000001",
        "equivocations/dev-1/00000000000000000001/ab",
        "blobs/ab",
        "blobrefs/ab",
        "checkpoints/dev-1/00000000000000000001",
    ];
    for key in evidence {
        s.put_if_absent(key, Bytes::from_static(b"e"), ObjectClass::Evidence)
            .await
            .unwrap();
        assert!(
            matches!(s.delete_state(key).await, Err(StoreError::Immutable(ref k)) if k == key),
            "{key}"
        );
        assert!(s.exists(key).await.unwrap(), "{key}");
    }
    // Refused before any request: even an absent evidence key.
    assert!(matches!(
        s.delete_state("records/dev-9/00000000000000000000").await,
        Err(StoreError::Immutable(_))
    ));
    assert!(matches!(
        s.delete_state("../outbox/x").await,
        Err(StoreError::InvalidKey(_))
    ));

    for key in [
        "uploads/ab/00000000000000000000",
        "outbox/ab",
        "delivered/sqs/ab",
    ] {
        s.put_if_absent(key, Bytes::from_static(b"s"), ObjectClass::State)
            .await
            .unwrap();
        s.delete_state(key).await.unwrap();
        assert!(!s.exists(key).await.unwrap(), "{key}");
        assert_eq!(s.get(key).await.unwrap(), None);
        // Absent is fine.
        s.delete_state(key).await.unwrap();
        // The delete left a delete marker as the current version: the key counts as absent
        // for If-None-Match, so it can be written again.
        let again = s
            .put_if_absent(key, Bytes::from_static(b"t"), ObjectClass::State)
            .await
            .unwrap();
        assert_eq!(again, PutOutcome::Created, "{key}");
        assert_eq!(s.get(key).await.unwrap().unwrap(), Bytes::from_static(b"t"));
    }
}

#[tokio::test(flavor = "multi_thread")]
async fn connect_refuses_a_bucket_without_object_lock() {
    let cfg = common::s3_config("nolock");
    let raw = common::raw_s3_client(&cfg).await;
    raw.create_bucket()
        .bucket(&cfg.bucket)
        .send()
        .await
        .unwrap();
    // create_bucket = true leaves an existing bucket alone, and the check still refuses it.
    let err = S3Store::connect(&cfg)
        .await
        .expect_err("a bucket without Object Lock must be refused");
    let msg = err.to_string();
    assert!(matches!(err, StoreError::Backend(_)), "{err:?}");
    assert!(
        msg.contains("Object Lock") && msg.contains(&cfg.bucket),
        "{msg}"
    );

    // A bucket that does not exist, without create_bucket: an error naming the S3 code.
    let mut missing = common::s3_config("missing");
    missing.create_bucket = false;
    let err = S3Store::connect(&missing)
        .await
        .expect_err("no such bucket");
    assert!(err.to_string().contains("NoSuchBucket"), "{err}");

    // Creating is idempotent: a second connect to a created bucket works.
    let (_s, cfg) = store("twice").await;
    S3Store::connect(&cfg).await.unwrap();
    let head = raw
        .get_object_lock_configuration()
        .bucket(&cfg.bucket)
        .send()
        .await
        .unwrap();
    assert_eq!(
        head.object_lock_configuration()
            .and_then(|c| c.object_lock_enabled())
            .map(|e| e.as_str()),
        Some("Enabled")
    );
}

#[tokio::test(flavor = "multi_thread")]
async fn concurrent_puts_of_one_key_create_exactly_once() {
    let (_s, cfg) = store("race").await;
    let raw = common::raw_s3_client(&cfg).await;
    // Several replicas, each with its own client and connection pool.
    let mut replicas = Vec::new();
    for _ in 0..4 {
        replicas.push(Arc::new(S3Store::connect(&cfg).await.unwrap()));
    }
    for round in 0..10 {
        let key = format!("records/dev-race/{round:020}");
        let mut tasks = tokio::task::JoinSet::new();
        for i in 0..24 {
            let s = replicas[i % replicas.len()].clone();
            let key = key.clone();
            tasks.spawn(async move {
                let body = Bytes::from(format!("writer {i}"));
                let out = s
                    .put_if_absent(&key, body.clone(), ObjectClass::Evidence)
                    .await
                    .unwrap();
                (out, body)
            });
        }
        let mut created = Vec::new();
        let mut bodies = HashSet::new();
        while let Some(r) = tasks.join_next().await {
            let (out, body) = r.unwrap();
            bodies.insert(body.clone());
            if out == PutOutcome::Created {
                created.push(body);
            }
        }
        assert_eq!(bodies.len(), 24);
        assert_eq!(created.len(), 1, "round {round}: {created:?}");
        let stored = replicas[0].get(&key).await.unwrap().unwrap();
        assert_eq!(stored, created[0], "round {round}");
        assert_eq!(
            versions(&raw, &cfg.bucket, &key).await.len(),
            1,
            "round {round}: a losing writer left a version"
        );
    }
}

/// A gate over `store` whose metrics are `metrics` (the store counts tampering there too).
fn gate_with_metrics(
    store: S3Store,
    metrics: Arc<eds_cloud::metrics::Metrics>,
    d: &support::Device,
) -> Arc<eds_cloud::gate::Gate> {
    Arc::new(eds_cloud::gate::Gate::new(
        Arc::new(store.with_metrics(metrics.clone())),
        eds_cloud::registry::Registry::from_devices(&[d.registry_entry("active")]).unwrap(),
        ed25519_dalek::SigningKey::from_bytes(&[0xc1; 32]),
        "edgesentry/cloud/test".into(),
        None,
        metrics,
    ))
}

#[tokio::test(flavor = "multi_thread")]
async fn forged_versions_over_records_are_ignored_after_a_restart_and_counted() {
    use eds_proto::record::RecordKind;
    let (s, cfg) = store("forged").await;
    let raw = common::raw_s3_client(&cfg).await;
    let mut d = support::Device::new("dev-forged", 9);
    for _ in 0..4 {
        d.append(RecordKind::Sweep, &[], b"sweep");
    }
    let gate = gate_with_metrics(s.clone(), Arc::default(), &d);
    let out = gate.submit(&d.id, &support::batch(&d, 0..4)).await.unwrap();
    assert_eq!(out.stored, 4);
    drop(gate);

    // Plain PUTs (no If-None-Match) over records 1 and 2, twice over 2, and a delete marker
    // over record 3: each key keeps its locked original as its oldest version.
    for (seq, times) in [(1u64, 1), (2, 2)] {
        for i in 0..times {
            raw.put_object()
                .bucket(&cfg.bucket)
                .key(format!("records/{}/{seq:020}", d.id))
                .body(ByteStream::from(format!("forged {i}").into_bytes()))
                .send()
                .await
                .expect("a plain PUT adds a version");
        }
    }
    let k3 = format!("records/{}/{:020}", d.id, 3);
    raw.delete_object()
        .bucket(&cfg.bucket)
        .key(&k3)
        .send()
        .await
        .expect("a DELETE without version id adds a delete marker");

    // "Restart": a new store and gate over the same bucket.
    let metrics = Arc::new(eds_cloud::metrics::Metrics::default());
    let s2 = S3Store::connect(&cfg).await.unwrap();
    let gate = gate_with_metrics(s2, metrics.clone(), &d);
    let head = gate.head(&d.id).await.expect("the device is still served");
    let head = head.expect("records are stored");
    assert_eq!(head.sequence, 3);
    assert_eq!(head.record_hash, hex::encode(d.records[3].hash));
    // Two versions over record 2, one over record 1, one delete marker over record 3.
    assert_eq!(
        metrics.get(eds_cloud::store::s3::TAMPERED_VERSIONS_METRIC),
        4
    );
    let stream = gate.records_stream(&d.id, 0, None).await.unwrap();
    assert_eq!(stream, support::batch(&d, 0..4), "the originals are served");
    // A re-send is still acknowledged as duplicates, not equivocation.
    let again = gate.submit(&d.id, &support::batch(&d, 0..4)).await.unwrap();
    assert_eq!((again.stored, again.duplicates), (0, 4));
    // And the metric is on /metrics.
    let app = support::router(gate.clone());
    let resp = tower::ServiceExt::oneshot(
        app,
        axum::http::Request::get("/metrics")
            .body(axum::body::Body::empty())
            .unwrap(),
    )
    .await
    .unwrap();
    let text = http_body_util::BodyExt::collect(resp.into_body())
        .await
        .unwrap()
        .to_bytes();
    let text = String::from_utf8_lossy(&text);
    assert!(
        text.contains("eds_tampered_object_versions_total 4"),
        "{text}"
    );
}

#[tokio::test(flavor = "multi_thread")]
async fn direct_get_of_a_forged_key_reads_the_original_and_counts_once() {
    let (s, cfg) = store("forged-get").await;
    let raw = common::raw_s3_client(&cfg).await;
    let metrics = Arc::new(eds_cloud::metrics::Metrics::default());
    let s = s.with_metrics(metrics.clone());
    let key = "checkpoints/dev-1/00000000000000000005";
    s.put_if_absent(key, Bytes::from_static(b"original"), ObjectClass::Evidence)
        .await
        .unwrap();
    raw.put_object()
        .bucket(&cfg.bucket)
        .key(key)
        .body(ByteStream::from_static(b"forged"))
        .send()
        .await
        .unwrap();
    // Not listed first: the current version carries no lock, so the store looks further.
    for _ in 0..2 {
        assert_eq!(
            s.get(key).await.unwrap().unwrap(),
            Bytes::from_static(b"original")
        );
    }
    assert_eq!(
        metrics.get(eds_cloud::store::s3::TAMPERED_VERSIONS_METRIC),
        1
    );
    assert_eq!(s.pinned_keys().len(), 1);
    // A delete marker over evidence does not make it absent.
    let key2 = "blobrefs/00ab";
    s.put_if_absent(key2, Bytes::from_static(b"ref"), ObjectClass::Evidence)
        .await
        .unwrap();
    raw.delete_object()
        .bucket(&cfg.bucket)
        .key(key2)
        .send()
        .await
        .unwrap();
    assert!(s.exists(key2).await.unwrap());
    assert_eq!(
        s.get(key2).await.unwrap().unwrap(),
        Bytes::from_static(b"ref")
    );
    assert_eq!(
        metrics.get(eds_cloud::store::s3::TAMPERED_VERSIONS_METRIC),
        2
    );
}

#[tokio::test(flavor = "multi_thread")]
async fn evidence_listing_pages_over_versions_and_keeps_keys_complete() {
    let (s, cfg) = store("list-versions").await;
    let raw = common::raw_s3_client(&cfg).await;
    let s = s.with_list_page(3);
    let keys: Vec<String> = (0..10).map(|i| format!("records/dev-p/{i:020}")).collect();
    for k in &keys {
        s.put_if_absent(k, Bytes::from(k.clone()), ObjectClass::Evidence)
            .await
            .unwrap();
    }
    // Forged versions on keys that fall on page boundaries.
    for k in [&keys[2], &keys[2], &keys[3], &keys[9]] {
        raw.put_object()
            .bucket(&cfg.bucket)
            .key(k)
            .body(ByteStream::from_static(b"forged"))
            .send()
            .await
            .unwrap();
    }
    assert_eq!(s.list("records/dev-p/", None, 100).await.unwrap(), keys);
    for limit in 1..=10 {
        let mut all = Vec::new();
        let mut after: Option<String> = None;
        loop {
            let page = s
                .list("records/dev-p/", after.as_deref(), limit)
                .await
                .unwrap();
            assert!(page.len() <= limit);
            let Some(last) = page.last().cloned() else {
                break;
            };
            all.extend(page);
            after = Some(last);
        }
        assert_eq!(all, keys, "limit {limit}");
    }
    let pinned: Vec<String> = s.pinned_keys().into_iter().map(|(k, _)| k).collect();
    assert_eq!(
        pinned,
        vec![keys[2].clone(), keys[3].clone(), keys[9].clone()]
    );
    for k in &keys {
        assert_eq!(s.get(k).await.unwrap().unwrap(), Bytes::from(k.clone()));
    }
}
