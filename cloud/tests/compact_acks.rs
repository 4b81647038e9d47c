//! Compact binary acknowledgements (docs/formats.md §3.1) through a real server (the router
//! served on a loopback port the way `eds-cloud serve` does) over a local WORM store, spoken
//! to over raw HTTP/1.1 so that every byte of an answer (status line, headers, body) is
//! counted: the layouts, the worked examples of formats.md, the sizes on the wire against the
//! JSON answers, and errors keeping the JSON envelope.

mod support;

use std::io::{Read, Write};
use std::net::{SocketAddr, TcpStream};

use eds_cloud::ack::{ACK_MEDIA_TYPE, CHUNK_ACK_FIXED_LEN, RECORDS_ACK_LEN};
use eds_cloud::api::{app, AppState};
use eds_cloud::config::Limits;
use eds_proto::record::RecordKind;
use support::*;

/// One answer as it came off the socket.
#[derive(Debug)]
struct Answer {
    status: u16,
    /// Status line and headers, lower case, without the blank line.
    head: String,
    body: Vec<u8>,
    /// Every byte of the answer: status line, headers, blank line, body.
    wire_bytes: usize,
}

impl Answer {
    fn header(&self, name: &str) -> Option<&str> {
        self.head.lines().find_map(|l| {
            let (n, v) = l.split_once(':')?;
            (n.trim() == name).then(|| v.trim())
        })
    }

    fn json(&self) -> serde_json::Value {
        serde_json::from_slice(&self.body)
            .unwrap_or_else(|e| panic!("not JSON ({e}): {}", String::from_utf8_lossy(&self.body)))
    }
}

/// A served router over a fresh local store with `devices` registered.
async fn serve(devices: &[eds_cloud::config::DeviceConfig]) -> (SocketAddr, tempfile::TempDir) {
    let dir = tempfile::tempdir().unwrap();
    let gate = local_gate(dir.path(), devices);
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
    (addr, dir)
}

/// One request on a keep-alive connection (so the answer carries no `connection: close`),
/// read to the end of its `content-length`.
fn raw(
    addr: SocketAddr,
    method: &str,
    path: &str,
    content_type: &str,
    accept: Option<&str>,
    body: &[u8],
) -> Answer {
    let mut s = TcpStream::connect(addr).unwrap();
    s.set_read_timeout(Some(std::time::Duration::from_secs(30)))
        .unwrap();
    let mut req = format!(
        "{method} {path} HTTP/1.1\r\nhost: x\r\ncontent-type: {content_type}\r\ncontent-length: {}\r\n",
        body.len()
    );
    if let Some(a) = accept {
        req.push_str(&format!("accept: {a}\r\n"));
    }
    req.push_str("\r\n");
    s.write_all(req.as_bytes()).unwrap();
    s.write_all(body).unwrap();
    let mut buf = Vec::new();
    let mut chunk = [0u8; 4096];
    let head_end = loop {
        if let Some(i) = buf.windows(4).position(|w| w == b"\r\n\r\n") {
            break i;
        }
        let n = s.read(&mut chunk).unwrap();
        assert!(n > 0, "connection closed inside the answer's head");
        buf.extend_from_slice(&chunk[..n]);
    };
    let head = String::from_utf8_lossy(&buf[..head_end]).to_ascii_lowercase();
    let length: usize = head
        .lines()
        .find_map(|l| l.strip_prefix("content-length:"))
        .expect("a content-length")
        .trim()
        .parse()
        .unwrap();
    while buf.len() < head_end + 4 + length {
        let n = s.read(&mut chunk).unwrap();
        assert!(n > 0, "connection closed inside the answer's body");
        buf.extend_from_slice(&chunk[..n]);
    }
    assert_eq!(buf.len(), head_end + 4 + length, "bytes after the answer");
    Answer {
        status: head.split(' ').nth(1).unwrap().parse().unwrap(),
        body: buf[head_end + 4..].to_vec(),
        wire_bytes: buf.len(),
        head,
    }
}

async fn post_records(
    addr: SocketAddr,
    d: &Device,
    range: std::ops::Range<usize>,
    compact: bool,
) -> Answer {
    let body = batch(d, range);
    let path = format!("/v1/devices/{}/records", d.id);
    let accept = compact.then_some(ACK_MEDIA_TYPE);
    tokio::task::spawn_blocking(move || {
        raw(
            addr,
            "POST",
            &path,
            "application/vnd.edgesentry.records",
            accept,
            &body,
        )
    })
    .await
    .unwrap()
}

async fn put_chunk(
    addr: SocketAddr,
    hash: &[u8; 32],
    offset: u64,
    bytes: &[u8],
    compact: bool,
) -> Answer {
    let path = format!("/v1/blobs/{}/chunks/{offset}", hex::encode(hash));
    let accept = compact.then_some(ACK_MEDIA_TYPE);
    let bytes = bytes.to_vec();
    tokio::task::spawn_blocking(move || {
        raw(
            addr,
            "PUT",
            &path,
            "application/octet-stream",
            accept,
            &bytes,
        )
    })
    .await
    .unwrap()
}

/// A device whose records look like an inspection mission's: a start, then sweeps with a
/// small JSON payload (about 215 bytes a record).
fn mission(records: usize) -> Device {
    let mut d = Device::new("robot-7", 7);
    d.append(RecordKind::MissionStart, &[], b"");
    while d.records.len() < records {
        let payload = format!(
            "{{\"sweep\":{},\"points\":48213,\"max_deviation_mm\":3.2}}",
            d.records.len()
        );
        d.append(RecordKind::Sweep, &[], payload.as_bytes());
    }
    d
}

fn u64_at(b: &[u8], at: usize) -> u64 {
    u64::from_be_bytes(b[at..at + 8].try_into().unwrap())
}

fn u32_at(b: &[u8], at: usize) -> u32 {
    u32::from_be_bytes(b[at..at + 4].try_into().unwrap())
}

/// Checks that the answer is a records acknowledgement with these fields.
fn check_records_ack(
    a: &Answer,
    first: u64,
    count: u32,
    stored: u32,
    duplicates: u32,
    head: u64,
    last: &[u8; 32],
) {
    assert_eq!(a.status, 200, "{a:?}");
    assert_eq!(a.header("content-type"), Some(ACK_MEDIA_TYPE), "{a:?}");
    let b = &a.body;
    assert_eq!(b.len(), RECORDS_ACK_LEN, "{a:?}");
    assert_eq!(&b[..2], b"R\x01");
    assert_eq!(u64_at(b, 2), first);
    assert_eq!(u32_at(b, 10), count);
    assert_eq!(u32_at(b, 14), stored);
    assert_eq!(u32_at(b, 18), duplicates);
    assert_eq!(u64_at(b, 22), head);
    assert_eq!(&b[30..62], last);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn records_ack_is_62_bytes_whatever_the_batch() {
    let d = mission(160);
    let (json_addr, _j) = serve(&[d.registry_entry("active")]).await;
    let (ack_addr, _a) = serve(&[d.registry_entry("active")]).await;

    let json = post_records(json_addr, &d, 0..80, false).await;
    assert_eq!(json.status, 200, "{json:?}");
    assert_eq!(json.header("content-type"), Some("application/json"));
    assert_eq!(json.json()["results"].as_array().unwrap().len(), 80);
    let ack = post_records(ack_addr, &d, 0..80, true).await;
    check_records_ack(&ack, 0, 80, 80, 0, 80, &d.records[79].hash);
    // The answer's headers: content-type, content-length and hyper's date, nothing else.
    let names: Vec<&str> = ack
        .head
        .lines()
        .skip(1)
        .filter_map(|l| l.split_once(':').map(|(n, _)| n))
        .collect();
    assert_eq!(
        names,
        ["content-type", "content-length", "date"],
        "{}",
        ack.head
    );
    let upstream: usize = batch(&d, 0..80).len();
    eprintln!(
        "batch of 80 records ({upstream} bytes upstream): JSON answer {} bytes on the wire ({} body), compact {} bytes ({} body)",
        json.wire_bytes,
        json.body.len(),
        ack.wire_bytes,
        ack.body.len()
    );
    assert!(
        ack.wire_bytes * 20 < json.wire_bytes,
        "{} vs {}",
        ack.wire_bytes,
        json.wire_bytes
    );
    assert!(ack.wire_bytes * 20 < upstream);

    // The next 80: same size.
    let next = post_records(ack_addr, &d, 80..160, true).await;
    check_records_ack(&next, 80, 80, 80, 0, 160, &d.records[159].hash);
    assert_eq!(next.wire_bytes, ack.wire_bytes);

    // A batch re-sent below the head: duplicates, the head beyond it, the hash its last
    // record's.
    let again = post_records(ack_addr, &d, 40..90, true).await;
    check_records_ack(&again, 40, 50, 0, 50, 160, &d.records[89].hash);
    // Partly stored, partly new.
    let (addr, _dir) = serve(&[d.registry_entry("active")]).await;
    post_records(addr, &d, 0..10, true).await;
    let mixed = post_records(addr, &d, 5..15, true).await;
    check_records_ack(&mixed, 5, 10, 5, 5, 15, &d.records[14].hash);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn chunk_ack_lists_the_received_ranges_and_no_chunks() {
    let content: Vec<u8> = (0..10_000u32).map(|i| (i % 251) as u8).collect();
    let mut d = Device::new("robot-7", 7);
    d.append(RecordKind::Report, &[&content], b"{}");
    let hash = eds_shared::sign::blob_hash(&content);
    let (addr, _dir) = serve(&[d.registry_entry("active")]).await;
    assert_eq!(post_records(addr, &d, 0..1, true).await.status, 200);

    let a = put_chunk(addr, &hash, 0, &content[..4096], true).await;
    assert_eq!(a.status, 200, "{a:?}");
    assert_eq!(a.header("content-type"), Some(ACK_MEDIA_TYPE));
    let b = &a.body;
    assert_eq!(b.len(), CHUNK_ACK_FIXED_LEN + 16);
    assert_eq!(&b[..3], b"C\x01\x00");
    assert_eq!(u64_at(b, 3), 10_000);
    assert_eq!(u64_at(b, 11), 10_000 - 4096);
    assert_eq!(u32_at(b, 19), 1);
    assert_eq!((u64_at(b, 23), u64_at(b, 31)), (0, 4096));

    let two = put_chunk(addr, &hash, 8192, &content[8192..], true).await;
    assert_eq!(two.body.len(), CHUNK_ACK_FIXED_LEN + 32);
    assert_eq!(u64_at(&two.body, 11), 4096);
    assert_eq!(u32_at(&two.body, 19), 2);
    assert_eq!(
        [u64_at(&two.body, 39), u64_at(&two.body, 47)],
        [8192, 10_000]
    );
    // The same state as JSON, for comparison: it lists every chunk with its hash.
    let json = raw_get(addr, &format!("/v1/blobs/{}", hex::encode(hash))).await;
    assert_eq!(json.json()["chunks"].as_array().unwrap().len(), 2);
    // Adjacent ranges coalesce; the last chunk completes the blob: no ranges.
    let mid = put_chunk(addr, &hash, 4096, &content[4096..6000], true).await;
    assert_eq!(u32_at(&mid.body, 19), 2);
    assert_eq!([u64_at(&mid.body, 23), u64_at(&mid.body, 31)], [0, 6000]);
    let done = put_chunk(addr, &hash, 6000, &content[6000..8192], true).await;
    assert_eq!(done.body, {
        let mut v = b"C\x01\x01".to_vec();
        v.extend_from_slice(&10_000u64.to_be_bytes());
        v.extend_from_slice(&0u64.to_be_bytes());
        v.extend_from_slice(&0u32.to_be_bytes());
        v
    });

    // Sizes on the wire: a second blob uploaded in the same steps with JSON answers.
    let content2: Vec<u8> = content.iter().map(|b| b ^ 0x5a).collect();
    d.append(RecordKind::Report, &[&content2], b"{}");
    let hash2 = eds_shared::sign::blob_hash(&content2);
    assert_eq!(post_records(addr, &d, 1..2, false).await.status, 200);
    put_chunk(addr, &hash2, 0, &content2[..4096], false).await;
    let json_two = put_chunk(addr, &hash2, 8192, &content2[8192..], false).await;
    assert_eq!(json_two.status, 200, "{json_two:?}");
    assert_eq!(json_two.json()["chunks"].as_array().unwrap().len(), 2);
    eprintln!(
        "chunk answer with 2 received ranges: JSON {} bytes on the wire ({} body), compact {} bytes ({} body); complete: compact {} bytes",
        json_two.wire_bytes,
        json_two.body.len(),
        two.wire_bytes,
        two.body.len(),
        done.wire_bytes
    );
    assert!(two.wire_bytes * 2 < json_two.wire_bytes);
}

async fn raw_get(addr: SocketAddr, path: &str) -> Answer {
    let path = path.to_owned();
    tokio::task::spawn_blocking(move || raw(addr, "GET", &path, "text/plain", None, b""))
        .await
        .unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn errors_keep_the_json_envelope() {
    let d = mission(4);
    let (addr, _dir) = serve(&[d.registry_entry("active")]).await;
    post_records(addr, &d, 0..2, true).await;
    let gap = post_records(addr, &d, 3..4, true).await;
    assert_eq!(gap.status, 422);
    assert_eq!(gap.header("content-type"), Some("application/json"));
    assert_eq!(gap.json()["error"]["code"], "sequence_gap");
    let unknown = [7u8; 32];
    let refused = put_chunk(addr, &unknown, 0, b"abc", true).await;
    assert_eq!(refused.status, 409);
    assert_eq!(refused.json()["error"]["code"], "blob_not_referenced");
    // `Accept` naming JSON, or nothing: JSON as before.
    let body = batch(&d, 2..4);
    let path = format!("/v1/devices/{}/records", d.id);
    let a = tokio::task::spawn_blocking(move || {
        raw(
            addr,
            "POST",
            &path,
            "application/vnd.edgesentry.records",
            Some("application/json, application/vnd.edgesentry.ack;q=0"),
            &body,
        )
    })
    .await
    .unwrap();
    assert_eq!(a.status, 200);
    assert_eq!(a.json()["stored"], 2);
}

/// The worked examples of docs/formats.md §3.1 are these bytes.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn formats_md_examples_are_what_the_server_sends() {
    let d = mission(5);
    let (addr, _dir) = serve(&[d.registry_entry("active")]).await;
    post_records(addr, &d, 0..2, true).await;
    let records = post_records(addr, &d, 2..5, true).await;
    check_records_ack(&records, 2, 3, 3, 0, 5, &d.records[4].hash);

    let content: Vec<u8> = (0..10_000u32).map(|i| (i % 251) as u8).collect();
    let mut b = Device::new("robot-8", 8);
    b.append(RecordKind::Report, &[&content], b"{}");
    let hash = eds_shared::sign::blob_hash(&content);
    let (addr, _dir) = serve(&[b.registry_entry("active")]).await;
    post_records(addr, &b, 0..1, true).await;
    put_chunk(addr, &hash, 0, &content[..4096], true).await;
    let chunk = put_chunk(addr, &hash, 8192, &content[8192..], true).await;

    let doc = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../docs/formats.md"))
        .unwrap();
    let missing: Vec<String> = [("records", &records.body), ("chunk", &chunk.body)]
        .into_iter()
        .map(|(what, bytes)| (what, hex::encode(bytes)))
        .filter(|(_, hex)| !doc.contains(hex))
        .map(|(what, hex)| format!("{what}: {hex}"))
        .collect();
    assert!(
        missing.is_empty(),
        "docs/formats.md §3.1 lacks the acknowledgement examples {missing:#?}"
    );
    // The record hash the records example ends with, as the document names it.
    assert!(doc.contains(&hex::encode(d.records[4].hash)));
}
