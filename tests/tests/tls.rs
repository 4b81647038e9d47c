//! TLS and device identity on a real `eds-cloud serve` (issue #15, part 1), with a PKI made
//! here by rcgen: HTTPS with a certificate reloaded on SIGHUP while a connection stays open;
//! `eds push --ca-file --client-cert --client-key`; a device whose registry entry pins its
//! client certificate writes only over a connection with it (`device_cert_required`,
//! `device_cert_mismatch`), and reads its own chain with it without a token; an expired
//! certificate and one of another CA are refused with `client_cert_invalid` naming why, and
//! nothing is written; plain HTTP off loopback is refused at start; the header timeout cuts a
//! slow-loris client and `max_connections` bounds the connections.

use std::io::{Read, Write};
use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use eds_tests::bin;
use eds_tests::ingest::*;
use rcgen::{
    BasicConstraints, CertificateParams, DnType, ExtendedKeyUsagePurpose, IsCa, KeyPair, SanType,
};
use serde_json::Value;

/// A CA and what it issued, written as PEM files.
struct Pki {
    cert: rcgen::Certificate,
    key: KeyPair,
    ca_file: PathBuf,
}

impl Pki {
    fn new(dir: &Path, name: &str) -> Pki {
        let key = KeyPair::generate().unwrap();
        let mut p = CertificateParams::new(Vec::<String>::new()).unwrap();
        p.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
        p.distinguished_name.push(DnType::CommonName, name);
        let cert = p.self_signed(&key).unwrap();
        let ca_file = dir.join(format!("{name}.pem"));
        std::fs::write(&ca_file, cert.pem()).unwrap();
        Pki { cert, key, ca_file }
    }

    /// Issues a certificate; writes NAME.pem and NAME.key; returns (cert, key, SHA-256 hex).
    fn issue(
        &self,
        dir: &Path,
        name: &str,
        server: bool,
        expired: bool,
    ) -> (PathBuf, PathBuf, String) {
        let key = KeyPair::generate().unwrap();
        let mut p = CertificateParams::new(vec!["localhost".to_owned()]).unwrap();
        p.subject_alt_names
            .push(SanType::IpAddress("127.0.0.1".parse().unwrap()));
        p.distinguished_name.push(DnType::CommonName, name);
        p.extended_key_usages = vec![if server {
            ExtendedKeyUsagePurpose::ServerAuth
        } else {
            ExtendedKeyUsagePurpose::ClientAuth
        }];
        if expired {
            p.not_before = rcgen::date_time_ymd(2020, 1, 1);
            p.not_after = rcgen::date_time_ymd(2021, 1, 1);
        }
        let cert = p.signed_by(&key, &self.cert, &self.key).unwrap();
        let (c, k) = (
            dir.join(format!("{name}.pem")),
            dir.join(format!("{name}.key")),
        );
        std::fs::write(&c, cert.pem()).unwrap();
        std::fs::write(&k, key.serialize_pem()).unwrap();
        (c, k, hex::encode(eds_shared::tls::cert_sha256(cert.der())))
    }
}

/// An HTTPS agent trusting `ca`, with a client certificate when given.
fn agent(ca: &Path, client: Option<(&Path, &Path)>) -> ureq::Agent {
    let tls = eds_shared::tls::ClientTls {
        ca_file: Some(ca.to_owned()),
        client_cert: client.map(|c| c.0.to_owned()),
        client_key: client.map(|c| c.1.to_owned()),
    };
    let config = eds_edge::push::client::tls_config(&tls).unwrap().unwrap();
    ureq::AgentBuilder::new()
        .tls_config(config)
        .timeout(Duration::from_secs(30))
        .build()
}

/// Status and JSON body of a request (errors included).
fn call(req: ureq::Request, body: Option<&[u8]>) -> (u16, Value) {
    let r = match body {
        Some(b) => req
            .set("Content-Type", "application/vnd.edgesentry.records")
            .send_bytes(b),
        None => req.call(),
    };
    let resp = match r {
        Ok(r) => r,
        Err(ureq::Error::Status(_, r)) => r,
        Err(e) => panic!("request failed: {e}"),
    };
    let status = resp.status();
    let text = resp.into_string().unwrap_or_default();
    (
        status,
        serde_json::from_str(&text).unwrap_or_else(|_| serde_json::json!({ "raw": text })),
    )
}

fn code(v: &Value) -> &str {
    v["error"]["code"].as_str().unwrap_or("")
}

fn s(p: &Path) -> String {
    p.display().to_string()
}

#[test]
fn device_certificates_bind_writes_and_refusals_name_the_reason() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let ca = Pki::new(dir, "fleet-ca");
    let other = Pki::new(dir, "stranger-ca");
    let (srv_cert, srv_key, _) = ca.issue(dir, "ingest", true, false);
    let (a_cert, a_key, a_fp) = ca.issue(dir, "robot-a", false, false);
    let (b_cert, b_key, b_fp) = ca.issue(dir, "robot-b", false, false);
    let (x_cert, x_key, _) = ca.issue(dir, "robot-old", false, true);
    let (y_cert, y_key, _) = other.issue(dir, "robot-fake", false, false);
    let key_a = eds_shared::keys::generate();
    let key_b = eds_shared::keys::generate();
    let (t_reg, e_reg) = {
        let out = Command::new(bin("eds-cloud"))
            .args(["token", "--name", "regulator", "--scope", "admin"])
            .output()
            .unwrap();
        (
            String::from_utf8_lossy(&out.stdout).trim().to_owned(),
            String::from_utf8_lossy(&out.stderr)
                .lines()
                .filter(|l| !l.starts_with('#'))
                .collect::<Vec<_>>()
                .join("\n"),
        )
    };
    let access = dir.join("access.toml");
    std::fs::write(&access, format!("{e_reg}\n")).unwrap();
    let config = dir.join("cloud.toml");
    std::fs::write(
        &config,
        format!(
            "listen = \"127.0.0.1:0\"\ncloud_key = {:?}\n{}\n\
             [tls]\ncert = {:?}\nkey = {:?}\nclient_ca = {:?}\n\n\
             [access]\nfile = {:?}\n\n\
             [[devices]]\nid = \"robot-a\"\nkeys = [{{ public_key = {:?} }}]\n\
             client_cert_sha256 = [{a_fp:?}]\n\n\
             [[devices]]\nid = \"robot-b\"\nkeys = [{{ public_key = {:?} }}]\n\
             client_cert_sha256 = [{b_fp:?}]\n",
            s(&dir.join("cloud.key")),
            local_store(&dir.join("store")),
            s(&srv_cert),
            s(&srv_key),
            s(&ca.ca_file),
            s(&access),
            pubkey_hex(&key_a),
            pubkey_hex(&key_b),
        ),
    )
    .unwrap();
    let cloud = Cloud::start(&config, &dir.join("cloud.log"));
    let url = cloud.url.clone();
    assert!(url.starts_with("https://127.0.0.1:"), "{url}");

    let db = dir.join("ledger-a");
    build_ledger(&db, &key_a, "robot-a", 4, "a", |s| {
        (s == 1).then(|| vec![9u8; 5000])
    });
    let batch = records_body(&db, 0..1);
    let records = format!("{url}/v1/devices/robot-a/records");
    let ca_file = ca.ca_file.as_path();

    // The public web roots do not know this CA: eds push without --ca-file cannot connect.
    let untrusting = push(&db, &url, &[]);
    assert_eq!(untrusting.code, 2, "{:?}", untrusting.json);
    assert_eq!(
        untrusting.json["error"]["code"], "tls",
        "{}",
        untrusting.json
    );
    assert!(
        untrusting.stderr.contains("--ca-file"),
        "{}",
        untrusting.stderr
    );
    // eds sync stops at once on it too, naming the fix, instead of retrying until it gives up.
    let t = Instant::now();
    let out = Command::new(bin("eds"))
        .args(["sync", "--db", &s(&db), "--url", &url, "--once", "--json"])
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert_eq!(out.status.code(), Some(2), "{text}");
    assert!(
        text.contains("\"tls\"") || text.contains("TLS failed"),
        "{text}"
    );
    assert!(t.elapsed() < Duration::from_secs(60), "{:?}", t.elapsed());
    // No client certificate: robot-a's pinned entry refuses its writes.
    let (st, v) = call(agent(ca_file, None).post(&records), Some(&batch));
    assert_eq!((st, code(&v)), (403, "device_cert_required"), "{v}");
    // robot-b's certificate for robot-a's records: refused, naming both.
    let (st, v) = call(
        agent(ca_file, Some((&b_cert, &b_key))).post(&records),
        Some(&batch),
    );
    assert_eq!((st, code(&v)), (403, "device_cert_mismatch"), "{v}");
    let msg = v["error"]["message"].as_str().unwrap();
    assert!(msg.contains("robot-b") && msg.contains("robot-a"), "{msg}");
    // Expired, or issued by another CA: refused before any work, naming why.
    for ((c, k), why) in [
        ((&x_cert, &x_key), "expired"),
        ((&y_cert, &y_key), "not issued by the configured client_ca"),
    ] {
        let (st, v) = call(agent(ca_file, Some((c, k))).post(&records), Some(&batch));
        assert_eq!((st, code(&v)), (403, "client_cert_invalid"), "{v}");
        assert!(v["error"]["message"].as_str().unwrap().contains(why), "{v}");
        // Even a read of the health probe's neighbours is refused on such a connection.
        let (st, v) = call(
            agent(ca_file, Some((c, k))).get(&format!("{url}/v1/devices/robot-a/head")),
            None,
        );
        assert_eq!((st, code(&v)), (403, "client_cert_invalid"), "{v}");
    }
    // Nothing was written by any of them.
    let head = |a: &ureq::Agent| {
        call(
            a.get(&format!("{url}/v1/devices/robot-a/head"))
                .set("Authorization", &format!("Bearer {t_reg}")),
            None,
        )
    };
    let (st, v) = head(&agent(ca_file, None));
    assert_eq!(st, 404, "nothing stored yet: {v}");

    // The device's own certificate: eds push works, and it reads its head without a token.
    let ok = push(
        &db,
        &url,
        &[
            "--ca-file",
            &s(ca_file),
            "--client-cert",
            &s(&a_cert),
            "--client-key",
            &s(&a_key),
        ],
    );
    assert_eq!(ok.code, 0, "{} {}", ok.stderr, ok.json);
    let (st, v) = call(
        agent(ca_file, Some((&a_cert, &a_key))).get(&format!("{url}/v1/devices/robot-a/head")),
        None,
    );
    assert_eq!((st, v["records"].as_u64()), (200, Some(4)), "{v}");
    // robot-a's certificate grants no read of robot-b (answered as unregistered).
    let (st, v) = call(
        agent(ca_file, Some((&a_cert, &a_key))).get(&format!("{url}/v1/devices/robot-b/head")),
        None,
    );
    assert_eq!((st, code(&v)), (401, "token_required"), "{v}");
    let (st, v) = head(&agent(ca_file, None));
    assert_eq!((st, v["records"].as_u64()), (200, Some(4)), "{v}");
    // Refusals are counted.
    let (_, m) = {
        let r = agent(ca_file, None)
            .get(&format!("{url}/metrics"))
            .set("Authorization", &format!("Bearer {t_reg}"))
            .call()
            .unwrap();
        (r.status(), r.into_string().unwrap())
    };
    assert!(
        m.contains("eds_client_cert_refused_total{code=\"device_cert_mismatch\"} 1"),
        "{m}"
    );
    assert!(m.contains("eds_connections_open"), "{m}");
}

/// One HTTP/1.1 GET on an open TLS stream (keep-alive); the status line.
fn get_on(tls: &mut rustls::StreamOwned<rustls::ClientConnection, TcpStream>) -> String {
    tls.write_all(b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
        .unwrap();
    let mut buf = Vec::new();
    let mut byte = [0u8; 1];
    // Head, then a body of content-length bytes.
    while !buf.ends_with(b"\r\n\r\n") {
        tls.read_exact(&mut byte).unwrap();
        buf.push(byte[0]);
    }
    let head = String::from_utf8_lossy(&buf).to_string();
    let len: usize = head
        .lines()
        .find_map(|l| {
            l.to_ascii_lowercase()
                .strip_prefix("content-length: ")
                .map(str::to_owned)
        })
        .and_then(|v| v.trim().parse().ok())
        .unwrap_or(0);
    let mut body = vec![0u8; len];
    tls.read_exact(&mut body).unwrap();
    head.lines().next().unwrap_or("").to_owned()
}

fn connect(addr: &str, ca: &Path) -> rustls::StreamOwned<rustls::ClientConnection, TcpStream> {
    let config = eds_shared::tls::client_config(
        &eds_shared::tls::ClientTls {
            ca_file: Some(ca.to_owned()),
            ..Default::default()
        },
        rustls::RootCertStore::empty,
    )
    .unwrap();
    let name = rustls::pki_types::ServerName::try_from("127.0.0.1").unwrap();
    let conn = rustls::ClientConnection::new(config, name).unwrap();
    rustls::StreamOwned::new(conn, TcpStream::connect(addr).unwrap())
}

fn server_cert_sha(tls: &rustls::StreamOwned<rustls::ClientConnection, TcpStream>) -> [u8; 32] {
    eds_shared::tls::cert_sha256(&tls.conn.peer_certificates().unwrap()[0])
}

#[test]
fn the_certificate_reloads_on_sighup_without_dropping_connections() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let ca = Pki::new(dir, "ops-ca");
    let (c1, k1, _) = ca.issue(dir, "ingest-2026", true, false);
    let (cert, key) = (dir.join("server.pem"), dir.join("server.key"));
    std::fs::copy(&c1, &cert).unwrap();
    std::fs::copy(&k1, &key).unwrap();
    let config = dir.join("cloud.toml");
    std::fs::write(
        &config,
        format!(
            "listen = \"127.0.0.1:0\"\ncloud_key = {:?}\n{}\n\
             [tls]\ncert = {:?}\nkey = {:?}\nreload_check_secs = 0\n",
            s(&dir.join("cloud.key")),
            local_store(&dir.join("store")),
            s(&cert),
            s(&key)
        ),
    )
    .unwrap();
    let cloud = Cloud::start(&config, &dir.join("cloud.log"));
    let addr = cloud.url.trim_start_matches("https://").to_owned();
    let mut old = connect(&addr, &ca.ca_file);
    assert!(get_on(&mut old).contains("200"));
    let first = server_cert_sha(&old);

    // A broken file is refused and the certificate in use stays.
    std::fs::write(&cert, "not a certificate").unwrap();
    let hangup_until = |line: &str| {
        let pid = cloud.pid().to_string();
        assert!(Command::new("kill")
            .args(["-HUP", &pid])
            .status()
            .unwrap()
            .success());
        wait_for(|| cloud.log().contains(line), line);
    };
    hangup_until("TLS reload failed");
    let mut c = connect(&addr, &ca.ca_file);
    assert!(get_on(&mut c).contains("200"));
    assert_eq!(server_cert_sha(&c), first);

    // The renewed certificate: SIGHUP, new connections get it, the old one still answers.
    let (c2, k2, _) = ca.issue(dir, "ingest-2027", true, false);
    std::fs::copy(&k2, &key).unwrap();
    std::fs::copy(&c2, &cert).unwrap();
    hangup_until("TLS configuration reloaded");
    let mut new = connect(&addr, &ca.ca_file);
    assert!(get_on(&mut new).contains("200"));
    assert_ne!(
        server_cert_sha(&new),
        first,
        "a new connection gets the new certificate"
    );
    assert!(
        get_on(&mut old).contains("200"),
        "the open connection survives"
    );
    assert_eq!(server_cert_sha(&old), first);
}

fn wait_for(mut f: impl FnMut() -> bool, what: &str) {
    let deadline = Instant::now() + Duration::from_secs(20);
    while !f() {
        assert!(Instant::now() < deadline, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(50));
    }
}

#[test]
fn plain_http_off_loopback_is_refused_at_start() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let config = dir.join("cloud.toml");
    // Serves with `listen` and more TOML: it must fail; its stderr.
    let refused = |listen: &str, more: &str| {
        std::fs::write(
            &config,
            format!(
                "listen = {listen:?}\ncloud_key = {:?}\n{}\n{more}",
                s(&dir.join("cloud.key")),
                local_store(&dir.join("store"))
            ),
        )
        .unwrap();
        let out = Command::new(bin("eds-cloud"))
            .args(["serve", "--config", &s(&config)])
            .output()
            .unwrap();
        assert!(!out.status.success());
        String::from_utf8_lossy(&out.stderr).into_owned()
    };
    let err = refused("0.0.0.0:0", "");
    assert!(
        err.contains("plain HTTP") && err.contains("[tls]") && err.contains("allow_plain_http"),
        "{err}"
    );
    // A TLS file that is not one is named at start.
    std::fs::write(dir.join("bad.pem"), "junk").unwrap();
    let bad = s(&dir.join("bad.pem"));
    let err = refused(
        "127.0.0.1:0",
        &format!("[tls]\ncert = {bad:?}\nkey = {bad:?}\n"),
    );
    assert!(
        err.contains("[tls] cert") && err.contains("bad.pem"),
        "{err}"
    );
}

#[test]
fn slow_headers_are_cut_and_connections_are_bounded() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let config = write_config(
        &dir.join("cloud.toml"),
        &dir.join("cloud.key"),
        &local_store(&dir.join("store")),
        &[],
        "[limits]\nheader_timeout_secs = 2\nmax_connections = 3\n",
    );
    let cloud = Cloud::start(&config, &dir.join("cloud.log"));
    let addr = cloud.url.trim_start_matches("http://").to_owned();
    // Slow-loris: a header section that never ends is cut after header_timeout_secs.
    let mut slow = TcpStream::connect(&addr).unwrap();
    slow.write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\n")
        .unwrap();
    slow.set_read_timeout(Some(Duration::from_secs(10)))
        .unwrap();
    let t = Instant::now();
    let mut buf = [0u8; 256];
    let n = slow.read(&mut buf).unwrap_or(0);
    assert!(
        t.elapsed() < Duration::from_secs(8),
        "cut by the header timeout"
    );
    let _ = n;
    drop(slow);
    // Three idle connections fill max_connections; a fourth is closed at once.
    let idle: Vec<TcpStream> = (0..3).map(|_| TcpStream::connect(&addr).unwrap()).collect();
    std::thread::sleep(Duration::from_millis(300));
    let mut fourth = TcpStream::connect(&addr).unwrap();
    fourth
        .set_read_timeout(Some(Duration::from_secs(5)))
        .unwrap();
    let _ = fourth.write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n");
    let got = fourth.read(&mut buf).unwrap_or(0);
    assert_eq!(
        got, 0,
        "the connection over max_connections is closed unanswered"
    );
    drop(idle);
    std::thread::sleep(Duration::from_millis(300));
    let (st, _) = http_get(&format!("{}/healthz", cloud.url));
    assert_eq!(st, 200, "a slot is free again");
}
