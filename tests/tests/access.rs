//! Scoped read access on a real `eds-cloud serve` (issue #15, part 2): the read routes need a
//! bearer token whose scopes grant the device; an ungranted device answers exactly as an
//! unregistered one; `/metrics` needs `admin`; health probes stay open; writes are
//! authenticated by their signatures; a token is revoked by editing the access file, without a
//! restart; `eds push` and `eds sync` carry a device's token.

use std::process::Command;
use std::time::Duration;

use eds_tests::bin;
use eds_tests::ingest::*;
use serde_json::Value;

/// `GET url` with an optional bearer token: status, JSON body (or `{"raw"}`), WWW-Authenticate.
fn get(url: &str, token: Option<&str>) -> (u16, Value, Option<String>) {
    let mut req = ureq::get(url).timeout(Duration::from_secs(30));
    if let Some(t) = token {
        req = req.set("Authorization", &format!("Bearer {t}"));
    }
    let resp = match req.call() {
        Ok(r) => r,
        Err(ureq::Error::Status(_, r)) => r,
        Err(e) => panic!("GET {url}: {e}"),
    };
    let status = resp.status();
    let www = resp.header("WWW-Authenticate").map(str::to_owned);
    let text = resp.into_string().unwrap_or_default();
    let body = serde_json::from_str(&text).unwrap_or_else(|_| serde_json::json!({"raw": text}));
    (status, body, www)
}

/// `eds-cloud token --name N --scope S…`: the token (stdout) and the entry (stderr).
fn make_token(name: &str, scopes: &[&str]) -> (String, String) {
    let mut cmd = Command::new(bin("eds-cloud"));
    cmd.args(["token", "--name", name]);
    for s in scopes {
        cmd.args(["--scope", s]);
    }
    let out = cmd.output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let token = String::from_utf8_lossy(&out.stdout).trim().to_owned();
    let entry = String::from_utf8_lossy(&out.stderr)
        .lines()
        .filter(|l| !l.starts_with('#'))
        .collect::<Vec<_>>()
        .join("\n");
    assert!(
        !entry.contains(&token),
        "the entry holds the hash, never the token"
    );
    (token, entry)
}

fn code(v: &Value) -> &str {
    v["error"]["code"].as_str().unwrap_or("")
}

#[test]
fn reads_need_a_token_that_grants_the_device_and_revocation_needs_no_restart() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let (dev_a, dev_b) = ("robot-a", "robot-b");
    let key_a = eds_shared::keys::generate();
    let key_b = eds_shared::keys::generate();
    let (t_dev, e_dev) = make_token("robot-a-uplink", &["device:robot-a:read"]);
    let (t_reg, e_reg) = make_token("regulator-north", &["fleet:north:read"]);
    let (t_con, e_con) = make_token("contractor-b", &["device:robot-b:read"]);
    let (t_adm, e_adm) = make_token("ops", &["admin"]);
    let access = dir.join("access.toml");
    let fleets = "[fleets]\nnorth = [\"robot-a\"]\n\n";
    std::fs::write(
        &access,
        format!("{fleets}{e_dev}\n{e_reg}\n{e_con}\n{e_adm}\n"),
    )
    .unwrap();
    let config = write_config(
        &dir.join("cloud.toml"),
        &dir.join("cloud.key"),
        &local_store(&dir.join("store")),
        &[(dev_a, &pubkey_hex(&key_a)), (dev_b, &pubkey_hex(&key_b))],
        &format!("[access]\nfile = {:?}\n", access.display().to_string()),
    );
    let cloud = Cloud::start(&config, &dir.join("cloud.log"));
    let url = &cloud.url;

    // Writes: signatures authenticate them; a device's push reads its head with its token.
    let db = dir.join("ledger-a");
    build_ledger(&db, &key_a, dev_a, 5, "a", |s| {
        (s == 2).then(|| vec![7u8; 3000])
    });
    let no_token = push(&db, url, &[]);
    assert_eq!(no_token.code, 1, "refused: {:?}", no_token.json);
    assert_eq!(
        no_token.json["error"]["code"], "token_required",
        "{}",
        no_token.json
    );
    let tok = dir.join("robot-a.token");
    std::fs::write(&tok, format!("{t_dev}\n")).unwrap();
    let ok = push(&db, url, &["--token-file", tok.to_str().unwrap()]);
    assert_eq!(ok.code, 0, "{}", ok.stderr);
    let db_b = dir.join("ledger-b");
    build_ledger(&db_b, &key_b, dev_b, 2, "b", |_| None);
    let tok_b = dir.join("robot-b.token");
    std::fs::write(&tok_b, &t_con).unwrap();
    assert_eq!(
        push(&db_b, url, &["--token-file", tok_b.to_str().unwrap()]).code,
        0
    );

    let head = |dev: &str, t: Option<&str>| get(&format!("{url}/v1/devices/{dev}/head"), t);
    // No token, a malformed or unknown one: 401 with WWW-Authenticate, whatever the device.
    let (s, v, www) = head(dev_a, None);
    assert_eq!((s, code(&v)), (401, "token_required"), "{v}");
    assert!(www.is_some_and(|w| w.starts_with("Bearer")));
    assert_eq!(code(&head("no-such-device", None).1), "token_required");
    assert_eq!(code(&head(dev_a, Some("eds_00")).1), "token_invalid");
    // The device's own token, the regulator's fleet, the admin.
    assert_eq!(head(dev_a, Some(&t_dev)).0, 200);
    assert_eq!(head(dev_a, Some(&t_reg)).1["records"], 5);
    assert_eq!(head(dev_a, Some(&t_adm)).0, 200);
    // Not granted: the same answer as an unregistered device (ids do not leak).
    let (s1, v1, _) = head(dev_b, Some(&t_reg));
    let (s2, v2, _) = head("no-such-device", Some(&t_adm));
    assert_eq!((s1, code(&v1)), (404, "unknown_device"), "{v1}");
    assert_eq!(s1, s2);
    assert_eq!(
        v1["error"]["message"].as_str().unwrap().replace(dev_b, "X"),
        v2["error"]["message"]
            .as_str()
            .unwrap()
            .replace("no-such-device", "X")
    );
    for route in ["records", "checkpoint", "bundle", "beacons"] {
        let (s, v, _) = get(&format!("{url}/v1/devices/{dev_a}/{route}"), Some(&t_con));
        assert_eq!((s, code(&v)), (404, "unknown_device"), "{route}: {v}");
        let (s, _, _) = get(&format!("{url}/v1/devices/{dev_a}/{route}"), Some(&t_reg));
        assert_ne!(s, 404, "{route} granted to the fleet");
    }
    // Blobs: readable by whoever may read a device that references them.
    let blob = hex::encode(blake3::hash(&[7u8; 3000]).as_bytes());
    let content = format!("{url}/v1/blobs/{blob}/content");
    assert_eq!(get(&content, Some(&t_reg)).0, 200);
    let (s, v, _) = get(&content, Some(&t_con));
    assert_eq!((s, code(&v)), (409, "blob_not_referenced"), "{v}");
    assert_eq!(code(&get(&content, None).1), "token_required");
    // Metrics: admin only; health probes open.
    let (s, v, _) = get(&format!("{url}/metrics"), Some(&t_reg));
    assert_eq!((s, code(&v)), (403, "forbidden"), "{v}");
    assert_eq!(get(&format!("{url}/metrics"), Some(&t_adm)).0, 200);
    assert_eq!(get(&format!("{url}/healthz"), None).0, 200);

    // Revoked by editing the file: refused within a few seconds, no restart.
    let revoked = e_reg.replace("scopes = ", "revoked = true\nscopes = ");
    std::fs::write(
        &access,
        format!("{fleets}{e_dev}\n{revoked}\n{e_con}\n{e_adm}\n"),
    )
    .unwrap();
    let mut last = Value::Null;
    for _ in 0..50 {
        let (_, v, _) = head(dev_a, Some(&t_reg));
        if code(&v) == "token_revoked" {
            last = v;
            break;
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    assert_eq!(code(&last), "token_revoked", "{last}");
    assert!(last["error"]["message"]
        .as_str()
        .unwrap()
        .contains("regulator-north"));
    // The uplink with its token (`eds sync`), as a robot under scoped access.
    build_ledger(&db, &key_a, dev_a, 3, "a2", |_| None);
    let out = Command::new(bin("eds"))
        .args(["sync", "--json", "--db"])
        .arg(&db)
        .args(["--url", url, "--token-file"])
        .arg(&tok)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert_eq!(head(dev_a, Some(&t_adm)).1["records"], 8);
}

#[test]
fn a_bad_access_file_stops_the_service_at_start_naming_the_entry() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let access = dir.join("access.toml");
    std::fs::write(
        &access,
        "[[tokens]]\nname = \"x\"\nsha256 = \"00\"\nscopes = [\"admin\"]\n",
    )
    .unwrap();
    let config = write_config(
        &dir.join("cloud.toml"),
        &dir.join("cloud.key"),
        &local_store(&dir.join("store")),
        &[],
        &format!("[access]\nfile = {:?}\n", access.display().to_string()),
    );
    let out = Command::new(bin("eds-cloud"))
        .args(["serve", "--config"])
        .arg(&config)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        err.contains("access.toml") && err.contains("sha256"),
        "{err}"
    );
    // A bad scope given to `eds-cloud token` is refused too.
    let out = Command::new(bin("eds-cloud"))
        .args(["token", "--name", "x", "--scope", "device:x:write"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("device:x:write"));
}

/// Abuse limits: a device or a source over its bucket gets `429 rate_limited` with
/// `Retry-After` before any work; health probes are not limited; a request slower than the
/// timeout gets `408 request_timeout`; bad limits stop the service at start naming the key.
#[test]
fn floods_are_answered_429_and_slow_requests_408() {
    use std::io::{Read, Write};
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let key = eds_shared::keys::generate();
    let config = write_config(
        &dir.join("cloud.toml"),
        &dir.join("cloud.key"),
        &local_store(&dir.join("store")),
        &[("robot-a", &pubkey_hex(&key))],
        "[rate]\nper_device_per_s = 0.5\nper_device_burst = 3\nper_source_per_s = 1\nper_source_burst = 10\nrequest_timeout_secs = 1\n",
    );
    let cloud = Cloud::start(&config, &dir.join("cloud.log"));
    let url = &cloud.url;
    let head = |d: &str| get(&format!("{url}/v1/devices/{d}/head"), None);
    // A stranger's refused requests naming the device do not drain the device's bucket
    // (404 no_records: nothing stored yet).
    for _ in 0..3 {
        assert_eq!(head("robot-a").0, 404);
    }
    // The device's accepted requests do: its first record (1 token), two heads (2 more).
    let db = dir.join("ledger-a");
    build_ledger(&db, &key, "robot-a", 1, "a", |_| None);
    let body = records_body(&db, 0..1);
    let (st, v) = http_send(
        "POST",
        &format!("{url}/v1/devices/robot-a/records"),
        "application/vnd.edgesentry.records",
        &body,
    );
    assert_eq!(st, 200, "{v}");
    assert_eq!(head("robot-a").0, 200);
    assert_eq!(head("robot-a").0, 200);
    let (s, v, _) = head("robot-a");
    assert_eq!((s, code(&v)), (429, "rate_limited"), "{v}");
    assert!(v["error"]["message"].as_str().unwrap().contains("device"));
    // Another device has its own bucket; the source's bucket (10) is nearly spent now.
    assert_ne!(head("robot-b").0, 429);
    for _ in 0..5 {
        assert_eq!(
            get(&format!("{url}/healthz"), None).0,
            200,
            "probes are not limited"
        );
    }
    let mut limited_source = false;
    for _ in 0..4 {
        let (s, v, _) = get(&format!("{url}/v1/blobs/{}", "0".repeat(64)), None);
        if s == 429 {
            assert!(
                v["error"]["message"].as_str().unwrap().contains("source"),
                "{v}"
            );
            limited_source = true;
        }
    }
    assert!(limited_source, "the source's bucket ran out");
    let resp = ureq::get(&format!("{url}/v1/devices/robot-a/head")).call();
    match resp {
        Err(ureq::Error::Status(429, r)) => {
            let after: u64 = r.header("Retry-After").unwrap().parse().unwrap();
            assert!((1..=3).contains(&after), "{after}");
        }
        other => panic!("expected 429, got {other:?}"),
    }
    std::thread::sleep(Duration::from_millis(2500));
    let (_, m, _) = get(&format!("{url}/metrics"), None);
    let text = m["raw"].as_str().unwrap_or_default().to_owned();
    assert!(
        text.contains("eds_rate_limited_total{scope=\"device\"}"),
        "{text}"
    );
    assert!(text.contains("eds_rate_limited_total{scope=\"source\"}"));

    // Slow-loris: a body that never comes is cut at the timeout with a JSON 408.
    let addr = url.trim_start_matches("http://");
    let mut c = std::net::TcpStream::connect(addr).unwrap();
    c.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    write!(
        c,
        "POST /v1/devices/robot-a/records HTTP/1.1\r\nHost: x\r\nContent-Type: application/vnd.edgesentry.records\r\nContent-Length: 1000\r\n\r\nabc"
    )
    .unwrap();
    let mut answer = String::new();
    let _ = c.read_to_string(&mut answer);
    assert!(answer.starts_with("HTTP/1.1 408"), "{answer}");
    assert!(answer.contains("request_timeout"), "{answer}");

    // Bad limits: refused at start, naming the key.
    let bad = write_config(
        &dir.join("bad.toml"),
        &dir.join("cloud.key"),
        &local_store(&dir.join("store2")),
        &[],
        "[rate]\nper_source_per_s = -1\n",
    );
    let out = Command::new(bin("eds-cloud"))
        .args(["serve", "--config"])
        .arg(&bad)
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("[rate] per_source_per_s"));
}

/// Pending chunk uploads (unauthenticated writes) are capped per replica: a chunk of one blob
/// more than `limits.max_pending_uploads` is answered `429 over_quota` with `Retry-After` and
/// not stored; once the pending blob completes, the other's chunks are taken.
#[test]
fn pending_chunk_uploads_are_capped() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let key = eds_shared::keys::generate();
    let config = write_config(
        &dir.join("cloud.toml"),
        &dir.join("cloud.key"),
        &local_store(&dir.join("store")),
        &[("robot-a", &pubkey_hex(&key))],
        "[limits]\nmax_pending_uploads = 1\n",
    );
    let cloud = Cloud::start(&config, &dir.join("cloud.log"));
    let url = &cloud.url;
    let blob = |s: u64| vec![s as u8 + 1; 5000];
    let db = dir.join("ledger-a");
    build_ledger(&db, &key, "robot-a", 2, "a", |s| Some(blob(s)));
    let body = records_body(&db, 0..2);
    let (st, v) = http_send(
        "POST",
        &format!("{url}/v1/devices/robot-a/records"),
        "application/vnd.edgesentry.records",
        &body,
    );
    assert_eq!(st, 200, "{v}");
    let hash = |s: u64| hex::encode(blake3::hash(&blob(s)).as_bytes());
    let chunk = |s: u64, from: usize, to: usize| {
        let r = ureq::put(&format!("{url}/v1/blobs/{}/chunks/{from}", hash(s)))
            .set("Content-Type", "application/octet-stream")
            .send_bytes(&blob(s)[from..to]);
        match r {
            Ok(r) => (r.status(), None, r.into_string().unwrap()),
            Err(ureq::Error::Status(st, r)) => (
                st,
                r.header("Retry-After").map(str::to_owned),
                r.into_string().unwrap(),
            ),
            Err(e) => panic!("{e}"),
        }
    };
    assert_eq!(chunk(0, 0, 1000).0, 200);
    let (st, after, text) = chunk(1, 0, 1000);
    let v: Value = serde_json::from_str(&text).unwrap();
    assert_eq!((st, code(&v)), (429, "over_quota"), "{v}");
    assert_eq!(after.as_deref(), Some("60"));
    assert!(
        v["error"]["message"]
            .as_str()
            .unwrap()
            .contains("max_pending_uploads"),
        "{v}"
    );
    let (_, status, _) = get(&format!("{url}/v1/blobs/{}", hash(1)), None);
    assert_eq!(status["missing_bytes"], 5000, "nothing stored: {status}");
    // The pending blob completes: it stops counting.
    let (st, _, text) = chunk(0, 1000, 5000);
    assert_eq!(st, 200, "{text}");
    assert!(text.contains("\"complete\":true"), "{text}");
    assert_eq!(chunk(1, 0, 1000).0, 200);
}
