//! Flag fan-out against the real services: Mosquitto (the shared broker, plus a private one this
//! file starts and stops) and moto's SQS. `common::services()` starts the shared ones
//! (infra/services.sh).

mod common;

use std::collections::HashMap;
use std::io::{BufRead, BufReader};
use std::net::TcpListener;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{mpsc, Arc};
use std::time::{Duration, Instant};

use async_trait::async_trait;
use aws_sdk_sqs::types::{MessageSystemAttributeName, QueueAttributeName};
use eds_cloud::config::{MqttConfig, SqsConfig};
use eds_cloud::flags::{FlagEvent, FlagSink, MqttSink, Outbox, SinkError, SqsSink};
use eds_cloud::layout;
use eds_cloud::store::local::LocalStore;
use eds_cloud::store::{ObjectClass, ObjectStore};
use eds_proto::{DeviceId, Record, RecordBody, RecordKind};
use serde_json::{json, Value};

// ---- helpers ----------------------------------------------------------------------------

static UNIQUE: AtomicU64 = AtomicU64::new(0);

/// A name no other run of these tests uses (queues, devices and client ids on shared services).
fn unique(prefix: &str) -> String {
    let now = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_millis();
    format!(
        "{prefix}-{}-{now}-{}",
        std::process::id(),
        UNIQUE.fetch_add(1, Ordering::Relaxed)
    )
}

/// A flag record (unsigned: the fan-out does not verify) and its record hash.
fn flag_record(device: &str, sequence: u64, payload: &[u8]) -> (Record, [u8; 32]) {
    let record = Record {
        body: RecordBody {
            kind: RecordKind::Flag,
            device_id: DeviceId::new(device).unwrap(),
            key_id: [7; 16],
            sequence,
            timestamp_ms: 1_700_000_000_000 + sequence,
            prev_hash: [1; 32],
            sensor_serial: "LIVOX-0001".into(),
            reference_model: None,
            software_version: "eds-test/1".into(),
            blobs: vec![],
            payload: payload.to_vec(),
        },
        signature: [0; 64],
    };
    let hash = *blake3::hash(&record.encode().unwrap()).as_bytes();
    (record, hash)
}

fn flag_event(device: &str, sequence: u64) -> FlagEvent {
    let payload = json!({
        "location": {"x_m": 1.25, "y_m": -3.5, "z_m": 12.0},
        "deviation_mm": 17.5,
        "class": "crack",
    });
    let (record, hash) = flag_record(device, sequence, payload.to_string().as_bytes());
    FlagEvent::from_record(&record, &hash)
}

fn open_store(dir: &Path) -> Arc<dyn ObjectStore> {
    Arc::new(LocalStore::open(dir).unwrap())
}

fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

fn sqs_client(endpoint: &str) -> aws_sdk_sqs::Client {
    let config = aws_sdk_sqs::Config::builder()
        .behavior_version(aws_sdk_sqs::config::BehaviorVersion::latest())
        .region(aws_sdk_sqs::config::Region::new("us-east-1"))
        .endpoint_url(endpoint)
        .http_client(eds_cloud::aws_http::https_client())
        .credentials_provider(aws_sdk_sqs::config::Credentials::new(
            "testing", "testing", None, None, "static",
        ))
        .build();
    aws_sdk_sqs::Client::from_conf(config)
}

async fn create_fifo_queue(client: &aws_sdk_sqs::Client) -> String {
    let name = format!("{}.fifo", unique("eds-flags"));
    client
        .create_queue()
        .queue_name(name)
        .attributes(QueueAttributeName::FifoQueue, "true")
        .attributes(QueueAttributeName::ContentBasedDeduplication, "false")
        .send()
        .await
        .expect("create the FIFO queue in moto")
        .queue_url()
        .expect("queue url")
        .to_owned()
}

/// One received SQS message: body, `record_hash` attribute, system attributes.
#[derive(Debug)]
struct Received {
    body: Value,
    record_hash: Option<String>,
    group_id: Option<String>,
    dedup_id: Option<String>,
}

/// Receives (and deletes) until a receive comes back empty.
async fn drain_queue(client: &aws_sdk_sqs::Client, url: &str) -> Vec<Received> {
    let mut out = Vec::new();
    loop {
        let r = client
            .receive_message()
            .queue_url(url)
            .max_number_of_messages(10)
            .wait_time_seconds(1)
            .message_attribute_names("All")
            .message_system_attribute_names(MessageSystemAttributeName::All)
            .send()
            .await
            .expect("receive_message");
        let messages = r.messages();
        if messages.is_empty() {
            return out;
        }
        for m in messages {
            let attrs = m.attributes();
            out.push(Received {
                body: serde_json::from_str(m.body().unwrap()).unwrap(),
                record_hash: m
                    .message_attributes()
                    .and_then(|a| a.get("record_hash"))
                    .and_then(|v| v.string_value())
                    .map(str::to_owned),
                group_id: attrs
                    .and_then(|a| a.get(&MessageSystemAttributeName::MessageGroupId))
                    .cloned(),
                dedup_id: attrs
                    .and_then(|a| a.get(&MessageSystemAttributeName::MessageDeduplicationId))
                    .cloned(),
            });
            client
                .delete_message()
                .queue_url(url)
                .receipt_handle(m.receipt_handle().unwrap())
                .send()
                .await
                .expect("delete_message");
        }
    }
}

fn count_by_hash(messages: &[Received]) -> HashMap<String, usize> {
    let mut counts = HashMap::new();
    for m in messages {
        *counts
            .entry(m.record_hash.clone().unwrap_or_default())
            .or_default() += 1;
    }
    counts
}

fn assert_event_json(v: &Value, e: &FlagEvent) {
    assert_eq!(v["device_id"], json!(e.device_id));
    assert_eq!(v["sequence"], json!(e.sequence));
    assert_eq!(v["timestamp_ms"], json!(e.timestamp_ms));
    assert_eq!(
        v["location"],
        json!({"x_m": 1.25, "y_m": -3.5, "z_m": 12.0})
    );
    assert_eq!(v["deviation_mm"], json!(17.5));
    assert_eq!(v["class"], json!("crack"));
    assert_eq!(v["record_hash"], json!(e.record_hash));
    assert_eq!(v.as_object().unwrap().len(), 7, "{v}");
}

/// An external `mosquitto_sub -t 'eds/flags/#' -C 1 -v` process, known to be subscribed.
struct Subscriber {
    child: Child,
    lines: mpsc::Receiver<String>,
}

impl Subscriber {
    /// `mosquitto_sub -t 'eds/flags/#' -C 1 -v`.
    fn start(host: &str, port: u16) -> Subscriber {
        Self::start_counting(host, port, 1)
    }

    /// The same, exiting after `count` messages.
    fn start_counting(host: &str, port: u16, count: usize) -> Subscriber {
        // -d prints the SUBACK, which tells when the subscription is in place; stdbuf keeps
        // the pipe line-buffered so we see it at once.
        let mut child = Command::new("stdbuf")
            .args(["-oL", "mosquitto_sub", "-h", host, "-p"])
            .arg(port.to_string())
            .args(["-t", "eds/flags/#", "-C"])
            .arg(count.to_string())
            .args(["-v", "-d", "-q", "1", "-i"])
            .arg(unique("eds-test-sub"))
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .expect("start mosquitto_sub (apt mosquitto-clients)");
        let stdout = child.stdout.take().unwrap();
        let (tx, lines) = mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines() {
                let Ok(line) = line else { break };
                if tx.send(line).is_err() {
                    break;
                }
            }
        });
        let deadline = Instant::now() + Duration::from_secs(15);
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            match lines.recv_timeout(left) {
                Ok(l) if l.contains("received SUBACK") => break,
                Ok(_) => {}
                Err(e) => panic!("mosquitto_sub on port {port} did not subscribe: {e}"),
            }
        }
        Subscriber { child, lines }
    }

    /// The `topic payload` line of the one message it takes (`-C 1`), then the process exits.
    fn message(self, timeout: Duration) -> (String, Value) {
        self.messages(1, timeout).pop().unwrap()
    }

    /// The `count` messages it was started for, then the process exits.
    fn messages(mut self, count: usize, timeout: Duration) -> Vec<(String, Value)> {
        let deadline = Instant::now() + timeout;
        let mut out = Vec::new();
        while out.len() < count {
            let left = deadline.saturating_duration_since(Instant::now());
            match self.lines.recv_timeout(left) {
                Ok(l) if l.starts_with("eds/flags/") => {
                    let (topic, payload) = l.split_once(' ').expect("-v prints 'topic payload'");
                    out.push((topic.to_owned(), serde_json::from_str(payload).unwrap()));
                }
                Ok(_) => {}
                Err(e) => panic!(
                    "{} of {count} flags reached mosquitto_sub within {timeout:?}: {e}",
                    out.len()
                ),
            }
        }
        let status = self.child.wait().unwrap();
        assert!(status.success(), "mosquitto_sub exited with {status}");
        out
    }
}

impl Drop for Subscriber {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// A Mosquitto broker of this test alone, on its own port.
struct PrivateBroker {
    port: u16,
    conf: PathBuf,
    log: PathBuf,
    child: Option<Child>,
}

fn mosquitto_bin() -> &'static str {
    if Path::new("/usr/sbin/mosquitto").exists() {
        "/usr/sbin/mosquitto"
    } else {
        "mosquitto"
    }
}

impl PrivateBroker {
    fn new(dir: &Path) -> PrivateBroker {
        Self::with_listener(dir, "allow_anonymous true\n")
    }

    /// A broker whose listener has these settings (TLS files, authentication).
    fn with_listener(dir: &Path, settings: &str) -> PrivateBroker {
        let port = free_port();
        let conf = dir.join("mosquitto.conf");
        std::fs::write(
            &conf,
            format!("listener {port} 127.0.0.1\n{settings}persistence false\nlog_dest stdout\n"),
        )
        .unwrap();
        PrivateBroker {
            port,
            conf,
            log: dir.join("mosquitto.log"),
            child: None,
        }
    }

    fn start(&mut self) {
        assert!(self.child.is_none());
        let log = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&self.log)
            .unwrap();
        let child = Command::new(mosquitto_bin())
            .arg("-c")
            .arg(&self.conf)
            .stdin(Stdio::null())
            .stdout(log.try_clone().unwrap())
            .stderr(log)
            .spawn()
            .expect("start mosquitto (apt mosquitto)");
        self.child = Some(child);
        let deadline = Instant::now() + Duration::from_secs(15);
        while std::net::TcpStream::connect(("127.0.0.1", self.port)).is_err() {
            if let Some(status) = self.child.as_mut().unwrap().try_wait().unwrap() {
                panic!(
                    "private mosquitto exited with {status}: {}",
                    std::fs::read_to_string(&self.log).unwrap_or_default()
                );
            }
            assert!(
                Instant::now() < deadline,
                "private mosquitto does not listen"
            );
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    /// Sends a signal (`STOP`, `CONT`) to the broker process.
    fn signal(&self, sig: &str) {
        let pid = self.child.as_ref().expect("running").id();
        let status = Command::new("kill")
            .arg(format!("-{sig}"))
            .arg(pid.to_string())
            .status()
            .unwrap();
        assert!(status.success());
    }

    fn stop(&mut self) {
        if let Some(mut child) = self.child.take() {
            let _ = child.kill();
            let _ = child.wait();
        }
    }
}

impl Drop for PrivateBroker {
    fn drop(&mut self) {
        self.stop();
    }
}

fn mqtt_config(host: &str, port: u16) -> MqttConfig {
    MqttConfig {
        host: host.to_owned(),
        port,
        client_id: unique("eds-cloud-test"),
        tls_ca: None,
        client_cert: None,
        client_key: None,
        username: None,
        password_file: None,
    }
}

async fn wait_until<F: std::future::Future<Output = bool>>(
    what: &str,
    timeout: Duration,
    mut check: impl FnMut() -> F,
) {
    let deadline = Instant::now() + timeout;
    while !check().await {
        assert!(Instant::now() < deadline, "timed out waiting for {what}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

// ---- (a) live delivery ------------------------------------------------------------------

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn enqueued_flag_reaches_mqtt_subscriber_and_sqs_queue() {
    let services = common::services();
    let mqtt_host = services.mqtt_host.to_string();
    let mqtt_port = services.mqtt_port;
    let dir = tempfile::tempdir().unwrap();
    let store = open_store(dir.path());

    let mqtt = Arc::new(MqttSink::new(&mqtt_config(&mqtt_host, mqtt_port)).unwrap());
    assert!(
        mqtt.wait_connected(Duration::from_secs(10)).await,
        "{mqtt:?}"
    );
    let client = sqs_client(&services.moto_url);
    let queue = create_fifo_queue(&client).await;
    // The production constructor: credentials from the environment (set by common).
    let sqs = Arc::new(
        SqsSink::new(&SqsConfig {
            queue_url: queue.clone(),
            endpoint: Some(services.moto_url.clone()),
            region: "us-east-1".into(),
        })
        .await,
    );

    let outbox = Arc::new(Outbox::new(store.clone(), vec![mqtt.clone(), sqs.clone()]));
    // A long interval: the flag must go out because enqueue wakes the publisher.
    let publisher = outbox.clone().spawn(Duration::from_secs(600));

    let subscriber = Subscriber::start(&mqtt_host, mqtt_port);
    let device = unique("dev-a");
    let event = flag_event(&device, 42);
    let hash = event.record_hash_bytes().unwrap();
    outbox.enqueue(&event).await.unwrap();

    let (topic, payload) = subscriber.message(Duration::from_secs(20));
    assert_eq!(topic, format!("eds/flags/{device}"));
    assert_event_json(&payload, &event);

    let mut received = Vec::new();
    let deadline = Instant::now() + Duration::from_secs(20);
    while received.is_empty() {
        assert!(Instant::now() < deadline, "no SQS message");
        received = drain_queue(&client, &queue).await;
    }
    assert_eq!(received.len(), 1, "{received:?}");
    let m = &received[0];
    assert_event_json(&m.body, &event);
    assert_eq!(m.record_hash.as_deref(), Some(event.record_hash.as_str()));
    assert_eq!(m.group_id.as_deref(), Some(device.as_str()));
    assert_eq!(m.dedup_id.as_deref(), Some(event.record_hash.as_str()));

    // Delivered to both: the entry is gone, the markers stay.
    let key = layout::outbox(&hash);
    wait_until(
        "the outbox entry to be removed",
        Duration::from_secs(10),
        || {
            let store = store.clone();
            let key = key.clone();
            async move { !store.exists(&key).await.unwrap() }
        },
    )
    .await;
    for sink in ["mqtt", "sqs"] {
        assert!(store.exists(&layout::delivered(sink, &hash)).await.unwrap());
        assert_eq!(outbox.metrics().published(sink), 1, "{sink}");
        assert_eq!(outbox.metrics().failed(sink), 0, "{sink}");
    }
    assert_eq!(outbox.metrics().pending(), 0);
    let mut text = String::new();
    outbox.metrics().render_prometheus(&mut text);
    assert!(
        text.contains("eds_flags_published_total{sink=\"mqtt\"} 1"),
        "{text}"
    );
    assert!(text.contains("eds_flags_pending 0"), "{text}");
    publisher.abort();
}

// ---- (b) broker down, then up -----------------------------------------------------------

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn broker_outage_delays_mqtt_only_and_sqs_is_sent_once() {
    let services = common::services();
    let dir = tempfile::tempdir().unwrap();
    let store = open_store(&dir.path().join("store"));
    let mut broker = PrivateBroker::new(dir.path());
    broker.start();

    let mqtt = Arc::new(
        MqttSink::with_ack_timeout(
            &mqtt_config("127.0.0.1", broker.port),
            Duration::from_secs(3),
        )
        .unwrap(),
    );
    assert!(
        mqtt.wait_connected(Duration::from_secs(10)).await,
        "{mqtt:?}"
    );
    let client = sqs_client(&services.moto_url);
    let queue = create_fifo_queue(&client).await;
    let sqs = Arc::new(SqsSink::from_client(client.clone(), queue.clone()));
    let outbox = Outbox::new(store.clone(), vec![mqtt.clone(), sqs.clone()]);

    // The broker goes away.
    broker.stop();
    let m = mqtt.clone();
    wait_until(
        "the sink to see the broker gone",
        Duration::from_secs(10),
        || {
            let m = m.clone();
            async move { !m.is_connected() }
        },
    )
    .await;
    let direct = mqtt.publish(&flag_event("dev-probe", 1)).await.unwrap_err();
    assert!(direct.is_retriable(), "{direct}");
    assert!(matches!(direct, SinkError::NotConnected(_)), "{direct}");

    let device = unique("dev-b");
    let event = flag_event(&device, 7);
    let hash = event.record_hash_bytes().unwrap();
    let key = layout::outbox(&hash);
    outbox.enqueue(&event).await.unwrap();

    let first = outbox.run_once().await.unwrap();
    assert_eq!(first.scanned, 1, "{first:?}");
    assert_eq!(first.failed, 1, "{first:?}");
    assert_eq!(first.published, 1, "{first:?}");
    assert_eq!(first.pending, 1, "{first:?}");
    assert_eq!(first.completed, 0, "{first:?}");
    assert!(
        first.last_error.as_deref().unwrap().starts_with("mqtt:"),
        "{first:?}"
    );
    assert!(store.exists(&key).await.unwrap(), "the entry must stay");
    assert!(store
        .exists(&layout::delivered("sqs", &hash))
        .await
        .unwrap());
    assert!(!store
        .exists(&layout::delivered("mqtt", &hash))
        .await
        .unwrap());

    // Still down: MQTT fails again, SQS is not sent again.
    let second = outbox.run_once().await.unwrap();
    assert_eq!(
        (second.failed, second.published, second.pending),
        (1, 0, 1),
        "{second:?}"
    );
    assert_eq!(outbox.metrics().published("sqs"), 1);
    assert_eq!(outbox.metrics().failed("mqtt"), 2);
    assert_eq!(outbox.metrics().pending(), 1);

    // The broker comes back on the same port: the sink reconnects by itself.
    broker.start();
    let subscriber = Subscriber::start("127.0.0.1", broker.port);
    let deadline = Instant::now() + Duration::from_secs(30);
    loop {
        let s = outbox.run_once().await.unwrap();
        if s.completed == 1 {
            assert_eq!(s.published, 1, "{s:?}");
            break;
        }
        assert!(Instant::now() < deadline, "MQTT never recovered: {s:?}");
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    let (topic, payload) = subscriber.message(Duration::from_secs(10));
    assert_eq!(topic, format!("eds/flags/{device}"));
    assert_event_json(&payload, &event);
    assert!(!store.exists(&key).await.unwrap());
    assert!(store
        .exists(&layout::delivered("mqtt", &hash))
        .await
        .unwrap());
    assert_eq!(outbox.metrics().published("sqs"), 1);
    assert_eq!(outbox.metrics().published("mqtt"), 1);
    assert_eq!(outbox.metrics().pending(), 0);

    // Enqueued again (an idempotent re-send of the record): the markers stop a second copy.
    outbox.enqueue(&event).await.unwrap();
    let again = outbox.run_once().await.unwrap();
    assert_eq!((again.published, again.completed), (0, 1), "{again:?}");

    // SQS saw exactly one message for this flag.
    let received = drain_queue(&client, &queue).await;
    assert_eq!(
        count_by_hash(&received).get(&event.record_hash),
        Some(&1),
        "{received:?}"
    );
    assert_eq!(received.len(), 1, "{received:?}");

    // The same event sent twice within the dedup window: the consumer gets one message.
    let queue2 = create_fifo_queue(&client).await;
    let sqs2 = SqsSink::from_client(client.clone(), queue2.clone());
    let twice = flag_event(&device, 8);
    sqs2.publish(&twice).await.unwrap();
    sqs2.publish(&twice).await.unwrap();
    let received = drain_queue(&client, &queue2).await;
    assert_eq!(
        count_by_hash(&received).get(&twice.record_hash),
        Some(&1),
        "{received:?}"
    );
    assert_eq!(received.len(), 1, "{received:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn mqtt_sink_waits_for_a_late_broker_and_acks_every_publish_of_a_burst() {
    let dir = tempfile::tempdir().unwrap();
    let mut broker = PrivateBroker::new(dir.path());
    // The sink starts before its broker exists.
    let mqtt = Arc::new(MqttSink::new(&mqtt_config("127.0.0.1", broker.port)).unwrap());
    let e = mqtt.publish(&flag_event("dev-late", 0)).await.unwrap_err();
    assert!(matches!(e, SinkError::NotConnected(_)), "{e}");
    assert!(!mqtt.wait_connected(Duration::from_millis(300)).await);

    broker.start();
    assert!(
        mqtt.wait_connected(Duration::from_secs(15)).await,
        "{mqtt:?}"
    );
    // More publishes at once than rumqttc's in-flight window (100): packet ids wrap around and
    // every waiter must still get its own PUBACK.
    const N: usize = 230;
    let subscriber = Subscriber::start_counting("127.0.0.1", broker.port, N);
    let device = unique("dev-burst");
    let events: Vec<FlagEvent> = (0..N as u64).map(|i| flag_event(&device, i)).collect();
    let tasks: Vec<_> = events
        .iter()
        .cloned()
        .map(|e| {
            let mqtt = mqtt.clone();
            tokio::spawn(async move { mqtt.publish(&e).await })
        })
        .collect();
    for t in tasks {
        t.await.unwrap().unwrap();
    }
    let got = subscriber.messages(N, Duration::from_secs(20));
    let hashes: std::collections::HashSet<String> = got
        .iter()
        .map(|(_, v)| v["record_hash"].as_str().unwrap().to_owned())
        .collect();
    assert_eq!(hashes.len(), N);
    assert!(events.iter().all(|e| hashes.contains(&e.record_hash)));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn mqtt_publish_is_ok_only_once_the_broker_acked() {
    let dir = tempfile::tempdir().unwrap();
    let mut broker = PrivateBroker::new(dir.path());
    broker.start();
    let mqtt = MqttSink::with_ack_timeout(
        &mqtt_config("127.0.0.1", broker.port),
        Duration::from_millis(1500),
    )
    .unwrap();
    assert!(
        mqtt.wait_connected(Duration::from_secs(10)).await,
        "{mqtt:?}"
    );
    mqtt.publish(&flag_event("dev-ack", 0)).await.unwrap();

    // A frozen broker keeps the TCP connection open but sends no PUBACK.
    let subscriber = Subscriber::start_counting("127.0.0.1", broker.port, 2);
    broker.signal("STOP");
    let started = Instant::now();
    let late = flag_event("dev-ack", 1);
    let e = mqtt.publish(&late).await.unwrap_err();
    assert!(matches!(e, SinkError::Timeout(_)), "{e}");
    assert!(e.is_retriable());
    assert!(started.elapsed() >= Duration::from_millis(1400));

    // Thawed, it takes the packet it had not read: a timeout means "maybe delivered", which
    // is why the outbox may send a copy twice.
    broker.signal("CONT");
    let event = flag_event("dev-ack", 2);
    mqtt.publish(&event).await.unwrap();
    let got: Vec<Value> = subscriber
        .messages(2, Duration::from_secs(10))
        .into_iter()
        .map(|(_, v)| v["record_hash"].clone())
        .collect();
    assert_eq!(got, vec![json!(late.record_hash), json!(event.record_hash)]);
}

// ---- (c) FlagEvent::from_record ---------------------------------------------------------

#[test]
fn flag_event_from_valid_missing_and_garbage_payloads() {
    let payload = json!({"location": {"lat": 1.3521, "lon": 103.8198}, "deviation_mm": 4, "class": "spalling", "extra": true});
    let (record, hash) = flag_record("dev-c", 3, payload.to_string().as_bytes());
    let e = FlagEvent::from_record(&record, &hash);
    assert_eq!(e.device_id, "dev-c");
    assert_eq!(e.sequence, 3);
    assert_eq!(e.timestamp_ms, 1_700_000_000_003);
    assert_eq!(e.location, Some(json!({"lat": 1.3521, "lon": 103.8198})));
    assert_eq!(e.deviation_mm, Some(4.0));
    assert_eq!(e.class.as_deref(), Some("spalling"));
    assert_eq!(e.record_hash, hex::encode(hash));
    assert_eq!(e.record_hash_bytes(), Some(hash));
    let v: Value = serde_json::from_slice(&e.to_json()).unwrap();
    assert_eq!(
        v,
        json!({
            "device_id": "dev-c", "sequence": 3, "timestamp_ms": 1_700_000_000_003u64,
            "location": {"lat": 1.3521, "lon": 103.8198}, "deviation_mm": 4.0,
            "class": "spalling", "record_hash": hex::encode(hash),
        })
    );
    assert_eq!(FlagEvent::from_json(&e.to_json()).unwrap(), e);

    let nulls = |payload: &[u8]| {
        let (record, hash) = flag_record("dev-c", 4, payload);
        let e = FlagEvent::from_record(&record, &hash);
        let v: Value = serde_json::from_slice(&e.to_json()).unwrap();
        assert_eq!(v.as_object().unwrap().len(), 7, "{v}");
        assert_eq!(v["device_id"], json!("dev-c"));
        assert_eq!(v["record_hash"], json!(hex::encode(hash)));
        (
            v["location"].clone(),
            v["deviation_mm"].clone(),
            v["class"].clone(),
        )
    };
    let none = (Value::Null, Value::Null, Value::Null);
    // Missing payload, garbage bytes, JSON that is not an object.
    assert_eq!(nulls(b""), none);
    assert_eq!(nulls(b"\xff\xfe not json {"), none);
    assert_eq!(nulls(b"{\"deviation_mm\": 3"), none);
    assert_eq!(nulls(b"[1, 2, 3]"), none);
    assert_eq!(nulls(b"12.5"), none);
    assert_eq!(nulls(b"{}"), none);
    // Wrong types become null, each field on its own.
    assert_eq!(
        nulls(br#"{"location": null, "deviation_mm": "12", "class": 5}"#),
        none
    );
    assert_eq!(
        nulls(br#"{"location": [1, 2], "deviation_mm": -0.5, "class": ["x"]}"#),
        (json!([1, 2]), json!(-0.5), Value::Null)
    );
    assert_eq!(
        nulls(br#"{"class": "crack"}"#),
        (Value::Null, Value::Null, json!("crack"))
    );
}

// ---- outbox logic with in-process sinks -------------------------------------------------

/// A sink in this process that records what it took and can be switched to fail.
#[derive(Debug)]
struct TestSink {
    name: &'static str,
    up: AtomicBool,
    retriable: bool,
    took: std::sync::Mutex<Vec<String>>,
}

impl TestSink {
    fn new(name: &'static str, retriable: bool) -> Arc<TestSink> {
        Arc::new(TestSink {
            name,
            up: AtomicBool::new(true),
            retriable,
            took: std::sync::Mutex::new(Vec::new()),
        })
    }
    fn took(&self) -> Vec<String> {
        self.took.lock().unwrap().clone()
    }
}

#[async_trait]
impl FlagSink for TestSink {
    fn name(&self) -> &'static str {
        self.name
    }
    async fn publish(&self, e: &FlagEvent) -> Result<(), SinkError> {
        if !self.up.load(Ordering::SeqCst) {
            return Err(if self.retriable {
                SinkError::NotConnected("down".into())
            } else {
                SinkError::Rejected("refused".into())
            });
        }
        self.took.lock().unwrap().push(e.record_hash.clone());
        Ok(())
    }
}

#[tokio::test(flavor = "multi_thread")]
async fn outbox_keeps_entries_until_every_sink_acked() {
    let dir = tempfile::tempdir().unwrap();
    let store = open_store(dir.path());
    let live = TestSink::new("live", true);
    let queue = TestSink::new("queue", false);
    let outbox = Outbox::new(store.clone(), vec![live.clone(), queue.clone()]);
    let events: Vec<FlagEvent> = (0..5).map(|i| flag_event("dev-o", i)).collect();

    live.up.store(false, Ordering::SeqCst);
    for e in &events {
        outbox.enqueue(e).await.unwrap();
    }
    assert_eq!(outbox.metrics().pending(), 5);
    // A retriable failure: tried once, then skipped for the rest of the pass.
    let s = outbox.run_once().await.unwrap();
    assert_eq!(
        (s.scanned, s.failed, s.skipped, s.published, s.pending),
        (5, 1, 4, 5, 5),
        "{s:?}"
    );
    assert_eq!(queue.took().len(), 5);

    // A non-retriable failure does not stop the pass, and the entries stay all the same.
    live.up.store(true, Ordering::SeqCst);
    queue.up.store(false, Ordering::SeqCst);
    outbox.enqueue(&flag_event("dev-o", 5)).await.unwrap();
    let s = outbox.run_once().await.unwrap();
    assert_eq!(
        (s.failed, s.published, s.completed, s.pending),
        (1, 6, 5, 1),
        "{s:?}"
    );
    assert_eq!(live.took().len(), 6);
    assert_eq!(outbox.metrics().failed("queue"), 1);

    queue.up.store(true, Ordering::SeqCst);
    let s = outbox.run_once().await.unwrap();
    assert_eq!((s.published, s.completed, s.pending), (1, 1, 0), "{s:?}");
    assert!(store
        .list(layout::OUTBOX_PREFIX, None, 100)
        .await
        .unwrap()
        .is_empty());
    assert_eq!(live.took().len(), 6);
    assert_eq!(queue.took().len(), 6);
    assert_eq!(outbox.metrics().pending(), 0);
    let s = outbox.run_once().await.unwrap();
    assert_eq!(s, Default::default());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn replicas_sharing_a_store_lose_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let store = open_store(dir.path());
    let sinks: Vec<Arc<TestSink>> = (0..3).map(|_| TestSink::new("live", true)).collect();
    let replicas: Vec<Arc<Outbox>> = sinks
        .iter()
        .map(|s| {
            Arc::new(Outbox::new(
                store.clone(),
                vec![s.clone() as Arc<dyn FlagSink>],
            ))
        })
        .collect();
    let handles: Vec<_> = replicas
        .iter()
        .map(|r| r.clone().spawn(Duration::from_millis(50)))
        .collect();
    let events: Vec<FlagEvent> = (0..40).map(|i| flag_event("dev-r", i)).collect();
    for (i, e) in events.iter().enumerate() {
        replicas[i % replicas.len()].enqueue(e).await.unwrap();
    }
    wait_until("the outbox to drain", Duration::from_secs(20), || {
        let store = store.clone();
        async move {
            store
                .list(layout::OUTBOX_PREFIX, None, 100)
                .await
                .unwrap()
                .is_empty()
        }
    })
    .await;
    for h in handles {
        h.abort();
    }
    let mut seen: HashMap<String, usize> = HashMap::new();
    for s in &sinks {
        for h in s.took() {
            *seen.entry(h).or_default() += 1;
        }
    }
    // Each entry's lease lets one replica publish it: exactly once, none lost.
    for e in &events {
        assert_eq!(
            seen.get(&e.record_hash).copied().unwrap_or(0),
            1,
            "{} lost or published twice",
            e.record_hash
        );
    }
    assert!(store.list("leases/", None, 100).await.unwrap().is_empty());
}

#[tokio::test(flavor = "multi_thread")]
async fn a_valid_lease_of_another_replica_is_respected_and_an_expired_one_taken_over() {
    let dir = tempfile::tempdir().unwrap();
    let store = open_store(dir.path());
    let sink = TestSink::new("live", true);
    let outbox = Outbox::new(store.clone(), vec![sink.clone() as Arc<dyn FlagSink>]);
    let e = flag_event("dev-l", 0);
    let hash = e.record_hash_bytes().unwrap();
    outbox.enqueue(&e).await.unwrap();
    let now = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_millis() as u64;
    let lease = |owner: &str, expires_ms: u64| {
        bytes::Bytes::from(
            serde_json::json!({"owner": owner, "expires_ms": expires_ms}).to_string(),
        )
    };
    // Another (live) replica holds it: not published.
    store
        .put_if_absent(
            &layout::lease(&hash, 0),
            lease("other", now + 60_000),
            ObjectClass::State,
        )
        .await
        .unwrap();
    let s = outbox.run_once().await.unwrap();
    assert_eq!(
        (s.published, s.leased_elsewhere, s.pending),
        (0, 1, 1),
        "{s:?}"
    );
    // Its holder died: once the lease expired, the next generation is taken and published.
    store
        .put_if_absent(
            &layout::lease(&hash, 1),
            lease("dead", now.saturating_sub(1)),
            ObjectClass::State,
        )
        .await
        .unwrap();
    let s = outbox.run_once().await.unwrap();
    assert_eq!((s.published, s.completed, s.pending), (1, 1, 0), "{s:?}");
    assert_eq!(sink.took(), vec![e.record_hash.clone()]);
    assert!(store
        .list(&layout::lease_prefix(&hash), None, 10)
        .await
        .unwrap()
        .is_empty());
}

#[test]
fn sink_errors_say_whether_to_retry() {
    assert!(SinkError::NotConnected("x".into()).is_retriable());
    assert!(SinkError::Timeout(Duration::from_secs(1)).is_retriable());
    assert!(SinkError::Transport("x".into()).is_retriable());
    assert!(!SinkError::Rejected("x".into()).is_retriable());
    assert_eq!(SinkError::Timeout(Duration::from_secs(1)).code(), "timeout");
}

/// The MQTT sink over TLS with a user name and password file (issue #15): it verifies the
/// broker against `tls_ca` and authenticates; a wrong password never connects; an unusable TLS
/// file is named when the sink is made.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn mqtt_sink_over_tls_with_credentials() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let ca_key = rcgen::KeyPair::generate().unwrap();
    let mut p = rcgen::CertificateParams::new(Vec::<String>::new()).unwrap();
    p.is_ca = rcgen::IsCa::Ca(rcgen::BasicConstraints::Unconstrained);
    let ca = p.self_signed(&ca_key).unwrap();
    let key = rcgen::KeyPair::generate().unwrap();
    let mut p = rcgen::CertificateParams::new(vec!["localhost".to_owned()]).unwrap();
    p.subject_alt_names
        .push(rcgen::SanType::IpAddress("127.0.0.1".parse().unwrap()));
    let cert = p.signed_by(&key, &ca, &ca_key).unwrap();
    for (name, pem) in [
        ("ca.pem", ca.pem()),
        ("server.pem", cert.pem()),
        ("server.key", key.serialize_pem()),
    ] {
        std::fs::write(d.join(name), pem).unwrap();
    }
    let passwd = d.join("passwd");
    let out = Command::new("mosquitto_passwd")
        .args(["-b", "-c"])
        .arg(&passwd)
        .args(["ingest", "s3cret-flag-pass"])
        .output()
        .expect("mosquitto_passwd (apt mosquitto)");
    assert!(out.status.success(), "{out:?}");
    let mut broker = PrivateBroker::with_listener(
        d,
        &format!(
            "certfile {}\nkeyfile {}\nallow_anonymous false\npassword_file {}\n",
            d.join("server.pem").display(),
            d.join("server.key").display(),
            passwd.display()
        ),
    );
    broker.start();
    let good = d.join("good.pass");
    std::fs::write(&good, "s3cret-flag-pass\n").unwrap();
    let bad = d.join("bad.pass");
    std::fs::write(&bad, "guess\n").unwrap();
    let config = |pass: &Path| MqttConfig {
        tls_ca: Some(d.join("ca.pem")),
        username: Some("ingest".into()),
        password_file: Some(pass.to_owned()),
        ..mqtt_config("127.0.0.1", broker.port)
    };
    let mqtt = MqttSink::new(&config(&good)).unwrap();
    assert!(
        mqtt.wait_connected(Duration::from_secs(15)).await,
        "{mqtt:?}: {}",
        std::fs::read_to_string(&broker.log).unwrap_or_default()
    );
    mqtt.publish(&flag_event(&unique("dev-tls"), 0))
        .await
        .expect("acknowledged over TLS");
    let wrong = MqttSink::new(&config(&bad)).unwrap();
    assert!(!wrong.wait_connected(Duration::from_secs(3)).await);
    // Plain MQTT to the TLS listener does not connect either.
    let plain = MqttSink::new(&mqtt_config("127.0.0.1", broker.port)).unwrap();
    assert!(!plain.wait_connected(Duration::from_secs(2)).await);
    let e = MqttSink::new(&MqttConfig {
        tls_ca: Some(d.join("missing-ca.pem")),
        ..mqtt_config("127.0.0.1", broker.port)
    })
    .unwrap_err();
    assert!(e.contains("missing-ca.pem"), "{e}");
    let e = MqttSink::new(&MqttConfig {
        password_file: Some(good.clone()),
        ..mqtt_config("127.0.0.1", broker.port)
    })
    .unwrap_err();
    assert!(e.contains("needs username"), "{e}");
}
