//! Out-of-order record batches (`limits.out_of_order_hold_ms`): a batch that starts beyond its
//! device's next sequence waits for the batches before it (sent in flight beside it on other
//! connections) instead of being refused `sequence_gap`, through a real server (the router
//! served on a loopback port the way `eds-cloud serve` does) over a local WORM store.
//!
//! The tests order their requests by the server's own counters (`eds_batches_held_total`),
//! never by sleeping, and assert no timing.

mod support;

use std::sync::Arc;
use std::time::Duration;

use eds_cloud::api::{app, AppState};
use eds_cloud::config::{DeviceConfig, Limits};
use eds_cloud::gate::{Gate, MAX_HELD_BATCHES};
use eds_cloud::metrics::Metrics;
use eds_cloud::registry::Registry;
use eds_cloud::store::local::LocalStore;
use eds_cloud::store::ObjectStore;
use eds_proto::record::RecordKind;
use serde_json::Value;
use support::*;

/// A served replica: its counters and base URL.
struct Replica {
    metrics: Arc<Metrics>,
    url: String,
}

impl Replica {
    fn get(&self, series: &str) -> u64 {
        self.metrics.get(series)
    }

    /// Waits (without a time limit of its own: the test harness's applies) until the counter
    /// `series` reaches `n`.
    async fn until(&self, series: &str, n: u64) {
        while self.get(series) < n {
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
    }
}

/// A gate over the local store in `dir` holding out-of-order batches for `hold`, served on a
/// loopback port.
async fn replica(dir: &std::path::Path, devices: &[DeviceConfig], hold: Duration) -> Replica {
    let store: Arc<dyn ObjectStore> = Arc::new(LocalStore::open(dir).unwrap());
    let metrics = Arc::new(Metrics::default());
    let gate = Arc::new(
        Gate::new(
            store,
            Registry::from_devices(devices).unwrap(),
            ed25519_dalek::SigningKey::from_bytes(&[0xc1; 32]),
            "edgesentry/cloud/test".into(),
            None,
            metrics.clone(),
        )
        .with_out_of_order_hold(hold),
    );
    let router = app(AppState {
        gate,
        limits: Limits::default(),
        started: std::time::Instant::now(),
        access: None,
        rate: None,
        request_timeout: std::time::Duration::from_secs(300),
        require_client_cert: false,
    });
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    tokio::spawn(async move {
        axum::serve(eds_cloud::conn::EnvelopeListener(listener), router)
            .await
            .unwrap();
    });
    Replica {
        metrics,
        url: format!("http://{addr}"),
    }
}

fn device(id: &str, seed: u8, records: usize) -> Arc<Device> {
    let mut d = Device::new(id, seed);
    d.append(RecordKind::MissionStart, &[], b"");
    while d.records.len() < records {
        d.append(RecordKind::Sweep, &[], b"{\"ok\":true}");
    }
    Arc::new(d)
}

/// `post` as a task of its own.
fn spawn_post(
    http: &reqwest::Client,
    url: &str,
    d: &Arc<Device>,
    range: std::ops::Range<usize>,
) -> tokio::task::JoinHandle<(u16, Value)> {
    let (http, url, d) = (http.clone(), url.to_owned(), d.clone());
    tokio::spawn(async move { post(&http, &url, &d, range).await })
}

/// `POST …/records` of `d`'s records `range`: status and JSON body.
async fn post(
    http: &reqwest::Client,
    url: &str,
    d: &Device,
    range: std::ops::Range<usize>,
) -> (u16, Value) {
    let resp = http
        .post(format!("{url}/v1/devices/{}/records", d.id))
        .header("content-type", "application/vnd.edgesentry.records")
        .body(batch(d, range))
        .send()
        .await
        .unwrap();
    let status = resp.status().as_u16();
    let body = resp.bytes().await.unwrap();
    let v = serde_json::from_slice(&body)
        .unwrap_or_else(|e| panic!("not JSON ({e}): {}", String::from_utf8_lossy(&body)));
    (status, v)
}

async fn get_text(http: &reqwest::Client, url: &str) -> (u16, String) {
    let resp = http.get(url).send().await.unwrap();
    let status = resp.status().as_u16();
    let body = resp.bytes().await.unwrap();
    (status, String::from_utf8_lossy(&body).into_owned())
}

async fn get_json(http: &reqwest::Client, url: &str) -> (u16, Value) {
    let (status, text) = get_text(http, url).await;
    (status, serde_json::from_str(&text).unwrap())
}

/// The answer of a batch must list exactly `range` of `d` with `status`.
fn check_answer(v: &Value, d: &Device, range: std::ops::Range<usize>, status: &str) {
    let results = v["results"].as_array().unwrap();
    assert_eq!(results.len(), range.len(), "{v}");
    for (r, i) in results.iter().zip(range.clone()) {
        assert_eq!(r["sequence"], i as u64, "{v}");
        assert_eq!(r["record_hash"], hex::encode(d.records[i].hash), "{v}");
        assert_eq!(r["status"], status, "{v}");
    }
}

/// The store's record keys of `device`.
async fn stored_records(dir: &std::path::Path, device: &str) -> Vec<String> {
    let store = LocalStore::open(dir).unwrap();
    store
        .list(&format!("records/{device}/"), None, 1000)
        .await
        .unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_batch_sent_ahead_waits_for_the_batch_before_it() {
    let dir = tempfile::tempdir().unwrap();
    let d = device("robot-7", 7, 10);
    let r = replica(
        dir.path(),
        &[d.registry_entry("active")],
        Duration::from_secs(60),
    )
    .await;
    let http = reqwest::Client::new();

    // Batch 2 first: it is held (not refused) ...
    let second = spawn_post(&http, &r.url, &d, 5..10);
    r.until("eds_batches_held_total", 1).await;
    assert!(!second.is_finished());
    // ... until batch 1, sent a moment later on another connection, is stored.
    let (s1, v1) = post(&http, &r.url, &d, 0..5).await;
    assert_eq!(s1, 200, "{v1}");
    check_answer(&v1, &d, 0..5, "stored");
    let (s2, v2) = second.await.unwrap();
    assert_eq!(s2, 200, "{v2}");
    check_answer(&v2, &d, 5..10, "stored");
    assert_eq!(v2["head"]["records"], 10);
    assert_eq!(v2["head"]["record_hash"], hex::encode(d.records[9].hash));

    // Each record stored once, none as a duplicate; nothing timed out.
    assert_eq!(r.get("eds_records_stored_total"), 10);
    assert_eq!(r.get("eds_records_duplicate_total"), 0);
    assert_eq!(r.get("eds_batches_held_timeout_total"), 0);
    let keys = stored_records(dir.path(), &d.id).await;
    assert_eq!(keys.len(), 10, "{keys:?}");
    let (s, head) = get_json(&http, &format!("{}/v1/devices/{}/head", r.url, d.id)).await;
    assert_eq!((s, head["records"].as_u64()), (200, Some(10)), "{head}");
    let (_, metrics) = get_text(&http, &format!("{}/metrics", r.url)).await;
    assert!(metrics.contains("eds_batches_held_total 1\n"), "{metrics}");
    assert!(
        metrics.contains("# HELP eds_batches_held_total record batches held"),
        "{metrics}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_batch_whose_predecessor_never_comes_is_refused_after_the_hold() {
    let dir = tempfile::tempdir().unwrap();
    let d = device("robot-7", 7, 10);
    let r = replica(
        dir.path(),
        &[d.registry_entry("active")],
        Duration::from_millis(300),
    )
    .await;
    let http = reqwest::Client::new();
    let (s, v) = post(&http, &r.url, &d, 0..2).await;
    assert_eq!(s, 200, "{v}");
    let (s, v) = post(&http, &r.url, &d, 5..10).await;
    assert_eq!(s, 422, "{v}");
    assert_eq!(v["error"]["code"], "sequence_gap", "{v}");
    assert_eq!(v["error"]["index"], 0, "{v}");
    assert_eq!(v["error"]["sequence"], 5, "{v}");
    assert_eq!(r.get("eds_batches_held_total"), 1);
    assert_eq!(r.get("eds_batches_held_timeout_total"), 1);
    assert_eq!(
        r.get("eds_records_rejected_total{code=\"sequence_gap\"}"),
        1
    );
    assert_eq!(stored_records(dir.path(), &d.id).await.len(), 2);
    // The device is not stuck: the rest of its chain goes in as usual.
    let (s, v) = post(&http, &r.url, &d, 2..10).await;
    assert_eq!(s, 200, "{v}");
    check_answer(&v, &d, 2..10, "stored");

    // With no hold configured, the same batch is refused at once, never held.
    let dir = tempfile::tempdir().unwrap();
    let r = replica(dir.path(), &[d.registry_entry("active")], Duration::ZERO).await;
    let (s, v) = post(&http, &r.url, &d, 0..2).await;
    assert_eq!(s, 200, "{v}");
    let (s, v) = post(&http, &r.url, &d, 5..10).await;
    assert_eq!(
        (s, v["error"]["code"].as_str()),
        (422, Some("sequence_gap"))
    );
    assert_eq!(r.get("eds_batches_held_total"), 0);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_held_batch_blocks_neither_its_device_nor_another_one() {
    let dir = tempfile::tempdir().unwrap();
    let x = device("robot-x", 7, 6);
    let y = device("robot-y", 8, 4);
    let reg = [x.registry_entry("active"), y.registry_entry("active")];
    let r = replica(dir.path(), &reg, Duration::from_secs(60)).await;
    let http = reqwest::Client::new();
    let (s, v) = post(&http, &r.url, &x, 0..2).await;
    assert_eq!(s, 200, "{v}");

    let held = spawn_post(&http, &r.url, &x, 4..6);
    r.until("eds_batches_held_total", 1).await;

    // Another device: stores, reads its head.
    let (s, v) = post(&http, &r.url, &y, 0..4).await;
    assert_eq!(s, 200, "{v}");
    check_answer(&v, &y, 0..4, "stored");
    let (s, h) = get_json(&http, &format!("{}/v1/devices/{}/head", r.url, y.id)).await;
    assert_eq!((s, h["records"].as_u64()), (200, Some(4)), "{h}");
    // The held device itself: its head is readable, a re-sent batch is acknowledged.
    let (s, h) = get_json(&http, &format!("{}/v1/devices/{}/head", r.url, x.id)).await;
    assert_eq!((s, h["records"].as_u64()), (200, Some(2)), "{h}");
    let (s, v) = post(&http, &r.url, &x, 0..2).await;
    assert_eq!(s, 200, "{v}");
    check_answer(&v, &x, 0..2, "duplicate");
    assert!(!held.is_finished());

    // The missing batch releases the held one.
    let (s, v) = post(&http, &r.url, &x, 2..4).await;
    assert_eq!(s, 200, "{v}");
    let (s, v) = held.await.unwrap();
    assert_eq!(s, 200, "{v}");
    check_answer(&v, &x, 4..6, "stored");
    assert_eq!(r.get("eds_batches_held_timeout_total"), 0);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn held_batches_are_capped_per_device_and_released_in_a_cascade() {
    let dir = tempfile::tempdir().unwrap();
    let n = MAX_HELD_BATCHES + 3;
    let d = device("robot-7", 7, n);
    let r = replica(
        dir.path(),
        &[d.registry_entry("active")],
        Duration::from_secs(60),
    )
    .await;
    let http = reqwest::Client::new();
    let (s, v) = post(&http, &r.url, &d, 0..1).await;
    assert_eq!(s, 200, "{v}");
    // One single-record batch for each sequence 2..=MAX_HELD_BATCHES + 1, all beyond the
    // next one (1).
    let held: Vec<_> = (2..=MAX_HELD_BATCHES + 1)
        .map(|seq| (seq, spawn_post(&http, &r.url, &d, seq..seq + 1)))
        .collect();
    r.until("eds_batches_held_total", MAX_HELD_BATCHES as u64)
        .await;
    // One more is refused at once.
    let last = MAX_HELD_BATCHES + 2;
    let (s, v) = post(&http, &r.url, &d, last..last + 1).await;
    assert_eq!(
        (s, v["error"]["code"].as_str()),
        (422, Some("sequence_gap")),
        "{v}"
    );
    assert_eq!(r.get("eds_batches_held_total"), MAX_HELD_BATCHES as u64);
    // Record 1 releases every held batch, each after the one before it.
    let (s, v) = post(&http, &r.url, &d, 1..2).await;
    assert_eq!(s, 200, "{v}");
    for (seq, h) in held {
        let (s, v) = h.await.unwrap();
        assert_eq!(s, 200, "{v}");
        check_answer(&v, &d, seq..seq + 1, "stored");
    }
    let (s, v) = post(&http, &r.url, &d, last..n).await;
    assert_eq!(s, 200, "{v}");
    assert_eq!(stored_records(dir.path(), &d.id).await.len(), n);
    assert_eq!(r.get("eds_records_duplicate_total"), 0);
    assert_eq!(r.get("eds_batches_held_timeout_total"), 0);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_held_batch_sees_records_another_replica_stored() {
    let dir = tempfile::tempdir().unwrap();
    let d = device("robot-7", 7, 8);
    let reg = [d.registry_entry("active")];
    let one = replica(dir.path(), &reg, Duration::from_secs(60)).await;
    let two = replica(dir.path(), &reg, Duration::from_secs(60)).await;
    let http = reqwest::Client::new();
    let held = spawn_post(&http, &one.url, &d, 4..8);
    one.until("eds_batches_held_total", 1).await;
    // The batch before it goes to replica two, which does not wake replica one: the held
    // batch finds the records in the store.
    let (s, v) = post(&http, &two.url, &d, 0..4).await;
    assert_eq!(s, 200, "{v}");
    let (s, v) = held.await.unwrap();
    assert_eq!(s, 200, "{v}");
    check_answer(&v, &d, 4..8, "stored");
    assert_eq!(stored_records(dir.path(), &d.id).await.len(), 8);
    assert_eq!(one.get("eds_batches_held_timeout_total"), 0);
    assert_eq!(one.get("eds_records_stored_total"), 4);
}
