//! Helpers for the end-to-end tests of `eds push` against `eds-cloud serve` processes: cloud
//! configs, starting and killing the service, the real services of `infra/services.sh` (moto for
//! S3 + SQS, Mosquitto), plain HTTP reads of the API, bundles checked with `eds-verify`, and
//! ledgers built through the ledger's public API.

use std::io::{BufRead, BufReader, Read};
use std::net::TcpListener;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{mpsc, OnceLock};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use ed25519_dalek::SigningKey;
use eds_edge::ledger::{Entry, Ledger};
use eds_proto::record::{DeviceId, RecordKind};
use eds_shared::sign::record_hash;
use serde_json::Value;

use crate::bin;

/// Credentials and region for moto (it accepts any), given to every child that talks to it.
pub const AWS_ENV: [(&str, &str); 3] = [
    ("AWS_ACCESS_KEY_ID", "testing"),
    ("AWS_SECRET_ACCESS_KEY", "testing"),
    ("AWS_REGION", "us-east-1"),
];

/// The workspace root.
pub fn workspace_root() -> PathBuf {
    PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/.."))
}

// ---- real services ---------------------------------------------------------------------------

/// Where moto and Mosquitto answer.
#[derive(Debug, Clone)]
pub struct Services {
    /// moto server (S3 and SQS), e.g. `http://127.0.0.1:5055`.
    pub moto_url: String,
    /// MQTT broker host.
    pub mqtt_host: String,
    /// MQTT broker port.
    pub mqtt_port: u16,
}

fn run_services(arg: &str) -> String {
    let out = Command::new("bash")
        .arg("infra/services.sh")
        .arg(arg)
        .current_dir(workspace_root())
        .output()
        .unwrap_or_else(|e| panic!("running bash infra/services.sh {arg}: {e}"));
    assert!(
        out.status.success(),
        "`bash infra/services.sh {arg}` failed ({}); these tests need the services.\nstdout:\n{}\nstderr:\n{}",
        out.status,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// Starts moto and Mosquitto once per test process (idempotent: `services.sh start`) and
/// returns their addresses. Panics when they cannot be started: the test fails, never skips.
pub fn services() -> &'static Services {
    static S: OnceLock<Services> = OnceLock::new();
    S.get_or_init(|| {
        run_services("start");
        let env = run_services("env");
        let get = |name: &str| -> String {
            env.lines()
                .find_map(|l| l.strip_prefix(name)?.strip_prefix('='))
                .unwrap_or_else(|| panic!("services.sh env printed no {name}:\n{env}"))
                .to_owned()
        };
        Services {
            moto_url: get("EDS_MOTO_URL"),
            mqtt_host: get("EDS_MQTT_HOST"),
            mqtt_port: get("EDS_MQTT_PORT").parse().expect("EDS_MQTT_PORT"),
        }
    })
}

/// A name unused by any earlier run against the same long-lived moto server: lower-case, at
/// most 63 characters (a valid S3 bucket name).
pub fn unique_name(tag: &str) -> String {
    static N: AtomicU64 = AtomicU64::new(0);
    let nanos = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .expect("clock after 1970")
        .as_nanos();
    let tag: String = tag
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() {
                c.to_ascii_lowercase()
            } else {
                '-'
            }
        })
        .take(24)
        .collect();
    format!(
        "{}-{}-{}-{:x}",
        tag.trim_matches('-'),
        std::process::id(),
        N.fetch_add(1, Ordering::Relaxed),
        nanos % (1 << 40)
    )
}

/// Runs a Python 3 script (boto3 comes with moto) with the moto credentials; returns stdout.
pub fn python(script: &str, args: &[&str]) -> String {
    let out = Command::new("python3")
        .arg("-c")
        .arg(script)
        .args(args)
        .envs(AWS_ENV)
        .output()
        .expect("run python3");
    assert!(
        out.status.success(),
        "python3 failed ({}):\n{}\n{}",
        out.status,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// Object keys under `prefix` in an S3 bucket of moto.
pub fn s3_keys(bucket: &str, prefix: &str) -> Vec<String> {
    let out = python(
        r#"
import sys, boto3
s3 = boto3.client("s3", endpoint_url=sys.argv[1], region_name="us-east-1")
for page in s3.get_paginator("list_objects_v2").paginate(Bucket=sys.argv[2], Prefix=sys.argv[3]):
    for o in page.get("Contents", []):
        print(o["Key"])
"#,
        &[&services().moto_url, bucket, prefix],
    );
    out.lines().map(str::to_owned).collect()
}

/// Creates a FIFO queue on moto's SQS (no content-based deduplication); returns its URL.
pub fn create_fifo_queue(tag: &str) -> String {
    let out = python(
        r#"
import sys, boto3
sqs = boto3.client("sqs", endpoint_url=sys.argv[1], region_name="us-east-1")
r = sqs.create_queue(QueueName=sys.argv[2],
                     Attributes={"FifoQueue": "true", "ContentBasedDeduplication": "false"})
print(r["QueueUrl"])
"#,
        &[&services().moto_url, &format!("{}.fifo", unique_name(tag))],
    );
    out.trim().to_owned()
}

/// Receives (and deletes) a queue's messages until `want` distinct `record_hash` attributes
/// arrived or `secs` passed; returns every message's `record_hash` attribute (with repeats).
pub fn sqs_drain(queue_url: &str, want: usize, secs: u64) -> Vec<String> {
    let out = python(
        r#"
import sys, json, time, boto3
sqs = boto3.client("sqs", endpoint_url=sys.argv[1], region_name="us-east-1")
url, want, deadline, got = sys.argv[2], int(sys.argv[3]), time.time() + float(sys.argv[4]), []
while time.time() < deadline and len(set(got)) < want:
    r = sqs.receive_message(QueueUrl=url, MaxNumberOfMessages=10, WaitTimeSeconds=1,
                            MessageAttributeNames=["All"])
    for m in r.get("Messages", []):
        got.append(m.get("MessageAttributes", {}).get("record_hash", {}).get("StringValue"))
        sqs.delete_message(QueueUrl=url, ReceiptHandle=m["ReceiptHandle"])
print(json.dumps(got))
"#,
        &[
            &services().moto_url,
            queue_url,
            &want.to_string(),
            &secs.to_string(),
        ],
    );
    serde_json::from_str(out.trim()).expect("the receive script prints JSON")
}

/// The `[flags]` TOML of a cloud publishing to the shared Mosquitto and to `queue_url`.
pub fn flags_config(queue_url: &str, client_id: &str) -> String {
    let s = services();
    format!(
        "[flags]\nretry_interval_secs = 1\n\n[flags.mqtt]\nhost = {:?}\nport = {}\nclient_id = {client_id:?}\n\n[flags.sqs]\nqueue_url = {queue_url:?}\nendpoint = {:?}\nregion = \"us-east-1\"\n",
        s.mqtt_host, s.mqtt_port, s.moto_url
    )
}

// ---- eds-cloud processes ---------------------------------------------------------------------

/// `[flags]` of a cloud config fanning flags out to the shared Mosquitto (retry every second),
/// with a client id unique to `tag`.
pub fn mqtt_flags(s: &Services, tag: &str) -> String {
    format!(
        "[flags]\nretry_interval_secs = 1\n\n[flags.mqtt]\nhost = {:?}\nport = {}\nclient_id = {:?}\n",
        s.mqtt_host,
        s.mqtt_port,
        unique_name(tag)
    )
}

/// TOML `[store]` of a local WORM directory.
pub fn local_store(dir: &Path) -> String {
    format!(
        "[store]\nkind = \"local\"\ndir = {:?}\n",
        dir.display().to_string()
    )
}

/// TOML `[store]` of a moto bucket, created (with Object Lock) by the service if missing.
pub fn s3_store(bucket: &str) -> String {
    format!(
        "[store]\nkind = \"s3\"\nbucket = {bucket:?}\nendpoint = {:?}\nregion = \"us-east-1\"\nforce_path_style = true\nretention_days = 1\ncreate_bucket = true\n",
        services().moto_url
    )
}

/// Writes an `eds-cloud` config: the cloud key file, a `[store]` section, the registered
/// devices `(id, public key hex)` and any further TOML (e.g. `[flags.mqtt]`).
pub fn write_config(
    path: &Path,
    cloud_key: &Path,
    store: &str,
    devices: &[(&str, &str)],
    extra: &str,
) -> PathBuf {
    let mut text = format!(
        "listen = \"127.0.0.1:0\"\ncloud_key = {:?}\n\n{store}\n",
        cloud_key.display().to_string()
    );
    for (id, key) in devices {
        text.push_str(&format!(
            "[[devices]]\nid = {id:?}\nkeys = [{{ public_key = {key:?} }}]\n\n"
        ));
    }
    text.push_str(extra);
    std::fs::write(path, text).expect("write the cloud config");
    path.to_owned()
}

/// A running `eds-cloud serve`; SIGKILLed when dropped.
#[derive(Debug)]
pub struct Cloud {
    child: Option<Child>,
    /// `http://127.0.0.1:PORT`, as the service printed it.
    pub url: String,
    log: PathBuf,
}

impl Cloud {
    /// Starts `eds-cloud serve --config CONFIG --listen 127.0.0.1:0`, its log (stderr) going to
    /// `log`, and waits for its `listening on http://ADDR` line.
    pub fn start(config: &Path, log: &Path) -> Cloud {
        let err = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(log)
            .expect("open the cloud log");
        let mut child = Command::new(bin("eds-cloud"))
            .args(["serve", "--config"])
            .arg(config)
            .args(["--listen", "127.0.0.1:0"])
            .envs(AWS_ENV)
            .env("RUST_LOG", "info")
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(err)
            .spawn()
            .expect("start eds-cloud");
        let stdout = child.stdout.take().expect("piped stdout");
        let (tx, rx) = mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines() {
                let Ok(line) = line else { break };
                let _ = tx.send(line);
            }
        });
        let deadline = Instant::now() + Duration::from_secs(60);
        let url = loop {
            let left = deadline.saturating_duration_since(Instant::now());
            match rx.recv_timeout(left) {
                Ok(line) => {
                    if let Some(url) = line.strip_prefix("listening on ") {
                        break url.trim().to_owned();
                    }
                }
                Err(e) => {
                    let _ = child.kill();
                    let status = child.wait();
                    panic!(
                        "eds-cloud printed no `listening on` line ({e}; {status:?}); log:\n{}",
                        std::fs::read_to_string(log).unwrap_or_default()
                    );
                }
            }
        };
        Cloud {
            child: Some(child),
            url,
            log: log.to_owned(),
        }
    }

    /// The service's process id.
    pub fn pid(&self) -> u32 {
        self.child.as_ref().map_or(0, Child::id)
    }

    /// SIGKILLs the service and reaps it.
    pub fn kill(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }

    /// The service's log so far.
    pub fn log(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }
}

impl Drop for Cloud {
    fn drop(&mut self) {
        self.kill();
    }
}

/// A local port with nothing listening on it.
pub fn dead_port() -> u16 {
    TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .expect("bind a free port")
        .port()
}

// ---- HTTP reads of the API -------------------------------------------------------------------

/// `GET url`: status and body (any status).
pub fn http_get(url: &str) -> (u16, Vec<u8>) {
    let resp = match ureq::get(url).timeout(Duration::from_secs(60)).call() {
        Ok(r) => r,
        Err(ureq::Error::Status(_, r)) => r,
        Err(e) => panic!("GET {url}: {e}"),
    };
    let status = resp.status();
    let mut body = Vec::new();
    resp.into_reader()
        .read_to_end(&mut body)
        .unwrap_or_else(|e| panic!("GET {url}: reading the body: {e}"));
    (status, body)
}

/// `METHOD url` with a body: status and body as JSON (`{"raw": ...}` when not JSON).
pub fn http_send(method: &str, url: &str, content_type: &str, body: &[u8]) -> (u16, Value) {
    let resp = match ureq::request(method, url)
        .set("Content-Type", content_type)
        .send_bytes(body)
    {
        Ok(r) => r,
        Err(ureq::Error::Status(_, r)) => r,
        Err(e) => panic!("{method} {url}: {e}"),
    };
    let status = resp.status();
    let text = resp.into_string().unwrap_or_default();
    let v = serde_json::from_str(&text).unwrap_or_else(|_| serde_json::json!({"raw": text}));
    (status, v)
}

/// The device's stored head (`None` on `404 no_records`).
pub fn cloud_head(url: &str, device: &str) -> Option<Value> {
    let (status, body) = http_get(&format!("{url}/v1/devices/{device}/head"));
    let v: Value = serde_json::from_slice(&body).unwrap_or(Value::Null);
    match status {
        200 => Some(v),
        404 if v["error"]["code"] == "no_records" => None,
        _ => panic!("GET head: {status} {v}"),
    }
}

/// Every stored record of a device, in order (`GET .../records`, a record stream).
pub fn cloud_records(url: &str, device: &str) -> Vec<Vec<u8>> {
    let (status, body) = http_get(&format!("{url}/v1/devices/{device}/records?from=0"));
    assert_eq!(
        status,
        200,
        "GET records: {}",
        String::from_utf8_lossy(&body)
    );
    eds_proto::stream::frames(&body)
        .expect("a record stream")
        .map(|f| f.expect("a whole frame").bytes.to_vec())
        .collect()
}

/// Downloads the device's evidence bundle (a tar of `bundle/`) and unpacks it in `into`;
/// returns the bundle folder.
pub fn fetch_bundle(url: &str, device: &str, into: &Path) -> PathBuf {
    let (status, body) = http_get(&format!("{url}/v1/devices/{device}/bundle"));
    assert_eq!(
        status,
        200,
        "GET bundle: {}",
        String::from_utf8_lossy(&body)
    );
    std::fs::create_dir_all(into).unwrap();
    tar::Archive::new(body.as_slice())
        .unpack(into)
        .expect("unpack the bundle tar");
    let dir = into.join("bundle");
    assert!(dir.join("records.bin").is_file(), "no bundle/records.bin");
    dir
}

/// Runs `eds-verify BUNDLE --pubkey KEY --json`; returns the exit code and the JSON verdict.
pub fn eds_verify(bundle: &Path, pubkey: &str) -> (i32, Value) {
    let out = Command::new(bin("eds-verify"))
        .arg(bundle)
        .args(["--pubkey", pubkey, "--json"])
        .output()
        .expect("run eds-verify");
    let v = serde_json::from_slice(&out.stdout).unwrap_or_else(|_| {
        serde_json::json!({"raw": String::from_utf8_lossy(&out.stdout), "stderr": String::from_utf8_lossy(&out.stderr)})
    });
    (out.status.code().unwrap_or(-1), v)
}

// ---- eds push --------------------------------------------------------------------------------

/// `eds push --db DB --url URL --json ARGS...`, started (not waited for).
pub fn spawn_push(db: &Path, url: &str, args: &[&str]) -> Child {
    Command::new(bin("eds"))
        .arg("push")
        .arg("--db")
        .arg(db)
        .args(["--url", url, "--json"])
        .args(args)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start eds push")
}

/// What an `eds push --json` run printed, and how it exited.
#[derive(Debug)]
pub struct PushRun {
    /// Exit code.
    pub code: i32,
    /// The JSON object it printed.
    pub json: Value,
    /// Its stderr.
    pub stderr: String,
}

/// Waits for a push started by [`spawn_push`].
pub fn finish_push(child: Child) -> PushRun {
    let out = child.wait_with_output().expect("wait for eds push");
    parse_push(&out)
}

fn parse_push(out: &Output) -> PushRun {
    let stdout = String::from_utf8_lossy(&out.stdout);
    let json = serde_json::from_str(stdout.trim())
        .unwrap_or_else(|_| serde_json::json!({"raw": stdout.to_string()}));
    PushRun {
        code: out.status.code().unwrap_or(-1),
        json,
        stderr: String::from_utf8_lossy(&out.stderr).into_owned(),
    }
}

/// Runs `eds push ... --json` to the end.
pub fn push(db: &Path, url: &str, args: &[&str]) -> PushRun {
    finish_push(spawn_push(db, url, args))
}

// ---- ledgers ---------------------------------------------------------------------------------

/// `eds keygen --out PATH`; returns the public key (hex) it prints.
pub fn keygen(path: &Path) -> String {
    let out = crate::run("eds", &["keygen", "--out", &path.display().to_string()]);
    assert!(out.status.success(), "eds keygen: {out:?}");
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .find_map(|l| l.strip_prefix("public_key "))
        .expect("keygen prints public_key")
        .to_owned()
}

/// `eds ledger append --db DB --key KEY --device-id DEVICE --kind KIND [--blob B]...
/// [--payload-file P]`; returns the record hash (hex) it prints.
pub fn append(
    db: &Path,
    key: &Path,
    device: &str,
    kind: &str,
    blobs: &[&Path],
    payload: Option<&Path>,
) -> String {
    let mut cmd = Command::new(bin("eds"));
    cmd.args(["ledger", "append", "--db"])
        .arg(db)
        .arg("--key")
        .arg(key)
        .args(["--device-id", device, "--kind", kind]);
    for b in blobs {
        cmd.arg("--blob").arg(b);
    }
    if let Some(p) = payload {
        cmd.arg("--payload-file").arg(p);
    }
    let out = cmd.output().expect("run eds ledger append");
    assert!(out.status.success(), "eds ledger append: {out:?}");
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .find_map(|l| l.strip_prefix("record_hash "))
        .expect("append prints record_hash")
        .to_owned()
}

/// Deterministic bytes: `len` bytes of the BLAKE3 XOF of `seed`.
pub fn pseudo_random(seed: &str, len: usize) -> Vec<u8> {
    let mut out = vec![0u8; len];
    blake3::Hasher::new()
        .update(seed.as_bytes())
        .finalize_xof()
        .fill(&mut out);
    out
}

/// Appends `n` sweep records to the ledger in `db` (created if missing) in batches, with the
/// blob `blob(i)` for record `i` when it gives one; `tag` goes into every payload (two ledgers
/// with different tags sign different records). Returns the record hashes of the whole ledger.
pub fn build_ledger(
    db: &Path,
    key: &SigningKey,
    device: &str,
    n: u64,
    tag: &str,
    blob: impl Fn(u64) -> Option<Vec<u8>>,
) -> Vec<[u8; 32]> {
    let ledger = Ledger::open(db).expect("open the ledger");
    let dev = DeviceId::new(device).expect("device id");
    let first = ledger.len().unwrap();
    let mut i = first;
    while i < first + n {
        let end = (i + 100).min(first + n);
        let entries: Vec<Entry> = (i..end)
            .map(|s| {
                let mut e = Entry::new(RecordKind::Sweep, dev.clone())
                    .with_payload(format!("{{\"sweep\":{s},\"tag\":{tag:?}}}").into_bytes());
                if let Some(content) = blob(s) {
                    e = e.with_blob(format!("scan-{s}.bin"), "application/octet-stream", content);
                }
                e
            })
            .collect();
        ledger.append_batch(key, entries).expect("append");
        i = end;
    }
    ledger_hashes(&ledger)
}

/// Records `range` of a (closed) ledger as the body of a record batch (formats §3).
pub fn records_body(db: &Path, range: std::ops::Range<u64>) -> Vec<u8> {
    let ledger = Ledger::open_existing(db).expect("open the ledger");
    let mut s = Vec::new();
    eds_proto::stream::write_header(&mut s);
    for r in ledger.range(range) {
        eds_proto::stream::write_frame(&mut s, &r.expect("read a record").1);
    }
    s
}

/// The record hashes of an open ledger, in order.
pub fn ledger_hashes(ledger: &Ledger) -> Vec<[u8; 32]> {
    let len = ledger.len().unwrap();
    ledger
        .range(0..len)
        .map(|r| record_hash(&r.expect("read a record").1))
        .collect()
}

/// Copies a (closed) ledger directory.
pub fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for entry in std::fs::read_dir(from).unwrap() {
        let entry = entry.unwrap();
        let target = to.join(entry.file_name());
        if entry.file_type().unwrap().is_dir() {
            copy_dir(&entry.path(), &target);
        } else {
            std::fs::copy(entry.path(), &target).unwrap();
        }
    }
}

/// Hex of the public half of a key.
pub fn pubkey_hex(key: &SigningKey) -> String {
    hex::encode(key.verifying_key().as_bytes())
}

/// `mosquitto_sub -t TOPIC -C COUNT -v -q 1` on the shared broker, known to be subscribed
/// (SIGKILLed when dropped).
#[derive(Debug)]
pub struct Subscriber {
    child: Child,
    lines: mpsc::Receiver<(Instant, String)>,
    /// The topic up to its first wildcard: message lines start with it.
    prefix: String,
}

impl Subscriber {
    /// Subscribes and waits for the broker's SUBACK; the process exits after `count` messages.
    pub fn start(host: &str, port: u16, topic: &str, count: usize) -> Subscriber {
        // -d prints the SUBACK (so we know the subscription is in place); stdbuf keeps the
        // pipe line-buffered.
        let mut child = Command::new("stdbuf")
            .args(["-oL", "mosquitto_sub", "-h", host, "-p"])
            .arg(port.to_string())
            .args(["-t", topic, "-C"])
            .arg(count.to_string())
            .args(["-v", "-d", "-q", "1", "-i"])
            .arg(unique_name("eds-e2e-sub"))
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .expect("start mosquitto_sub (apt mosquitto-clients)");
        let stdout = child.stdout.take().expect("piped stdout");
        let (tx, lines) = mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines() {
                let Ok(line) = line else { break };
                if tx.send((Instant::now(), line)).is_err() {
                    break;
                }
            }
        });
        let deadline = Instant::now() + Duration::from_secs(15);
        loop {
            match lines.recv_timeout(deadline.saturating_duration_since(Instant::now())) {
                Ok((_, l)) if l.contains("received SUBACK") => break,
                Ok(_) => {}
                Err(e) => panic!("mosquitto_sub did not subscribe: {e}"),
            }
        }
        let prefix = topic.split(['+', '#']).next().unwrap_or("").to_owned();
        Subscriber {
            child,
            lines,
            prefix,
        }
    }

    /// The next message's JSON payload, `None` when none arrives within `timeout`.
    pub fn next_message(&self, timeout: Duration) -> Option<Value> {
        let deadline = Instant::now() + timeout;
        loop {
            match self
                .lines
                .recv_timeout(deadline.saturating_duration_since(Instant::now()))
            {
                Ok((_, l)) if l.starts_with(&self.prefix) && l.contains(' ') => {
                    let (_, payload) = l.split_once(' ').expect("-v prints 'topic payload'");
                    return Some(
                        serde_json::from_str(payload)
                            .unwrap_or_else(|e| panic!("the payload is not JSON ({e}): {payload}")),
                    );
                }
                Ok(_) => {}
                Err(_) => return None,
            }
        }
    }

    /// The next `n` messages as `(arrival, topic, JSON payload)`; panics after `timeout`.
    pub fn messages(&self, n: usize, timeout: Duration) -> Vec<(Instant, String, Value)> {
        let deadline = Instant::now() + timeout;
        let mut out = Vec::new();
        while out.len() < n {
            match self
                .lines
                .recv_timeout(deadline.saturating_duration_since(Instant::now()))
            {
                Ok((at, l)) if l.starts_with(&self.prefix) && l.contains(' ') => {
                    let (topic, payload) = l.split_once(' ').expect("-v prints 'topic payload'");
                    let v = serde_json::from_str(payload)
                        .unwrap_or_else(|e| panic!("the payload is not JSON ({e}): {payload}"));
                    out.push((at, topic.to_owned(), v));
                }
                Ok(_) => {}
                Err(e) => panic!(
                    "{} of {n} messages reached mosquitto_sub within {timeout:?}: {e}",
                    out.len()
                ),
            }
        }
        out
    }
}

impl Drop for Subscriber {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}
