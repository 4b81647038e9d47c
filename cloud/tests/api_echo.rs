//! Oversized input gets the JSON error envelope with a short echo: a 10 KB device id is a 404
//! naming at most 64 characters of it, a 70 KB one (longer than the 65 534 bytes an `http::Uri`
//! can hold, so hyper answers before the router) a 414 with the envelope, through a real
//! server.

mod support;

use std::io::{Read, Write};

use axum::body::Body;
use axum::http::{Request, StatusCode};
use http_body_util::BodyExt;
use support::*;
use tower::ServiceExt;

fn app() -> (axum::Router, tempfile::TempDir) {
    let dir = tempfile::tempdir().unwrap();
    let d = Device::new("robot-7", 7);
    (
        router(local_gate(dir.path(), &[d.registry_entry("active")])),
        dir,
    )
}

/// Serves `app` on a loopback port the way `eds-cloud serve` does.
async fn serve(app: axum::Router) -> std::net::SocketAddr {
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    tokio::spawn(async move {
        axum::serve(eds_cloud::conn::EnvelopeListener(listener), app)
            .await
            .unwrap();
    });
    addr
}

/// One raw HTTP/1.1 GET; returns status, headers (lower case) and body.
fn raw_get(addr: std::net::SocketAddr, path: &str) -> (u16, String, String) {
    let mut s = std::net::TcpStream::connect(addr).unwrap();
    s.set_read_timeout(Some(std::time::Duration::from_secs(10)))
        .unwrap();
    write!(
        s,
        "GET {path} HTTP/1.1\r\nhost: x\r\nconnection: close\r\n\r\n"
    )
    .unwrap();
    let mut out = Vec::new();
    let _ = s.read_to_end(&mut out);
    let text = String::from_utf8_lossy(&out).into_owned();
    let (head, body) = text.split_once("\r\n\r\n").expect("a response head");
    let status = head.split(' ').nth(1).unwrap().parse().unwrap();
    (status, head.to_ascii_lowercase(), body.to_owned())
}

fn check_envelope(body: &str, code: &str) -> serde_json::Value {
    let v: serde_json::Value =
        serde_json::from_str(body).unwrap_or_else(|e| panic!("not JSON ({e}): {body:?}"));
    assert_eq!(v["error"]["code"], code, "{v}");
    let m = v["error"]["message"].as_str().unwrap();
    assert!(
        m.chars().count() < 200,
        "message too long: {} chars",
        m.len()
    );
    v
}

#[tokio::test]
async fn a_10kb_device_id_is_a_404_with_a_short_echo() {
    let (app, _dir) = app();
    let id = "a".repeat(10 * 1024);
    for path in [
        format!("/v1/devices/{id}/head"),
        format!("/v1/devices/{id}/records"),
        format!("/v1/devices/{id}/checkpoint"),
    ] {
        let resp = app
            .clone()
            .oneshot(Request::get(&path).body(Body::empty()).unwrap())
            .await
            .unwrap();
        assert_eq!(resp.status(), StatusCode::NOT_FOUND);
        let body = resp.into_body().collect().await.unwrap().to_bytes();
        let v = check_envelope(&String::from_utf8_lossy(&body), "unknown_device");
        let m = v["error"]["message"].as_str().unwrap();
        assert!(m.contains(&format!("{}…", "a".repeat(64))), "{m}");
    }
    // An unknown route echoes a cut path too.
    let resp = app
        .oneshot(
            Request::get(format!("/v2/{id}"))
                .body(Body::empty())
                .unwrap(),
        )
        .await
        .unwrap();
    assert_eq!(resp.status(), StatusCode::NOT_FOUND);
    let body = resp.into_body().collect().await.unwrap().to_bytes();
    check_envelope(&String::from_utf8_lossy(&body), "no_such_route");
}

#[tokio::test(flavor = "multi_thread")]
async fn oversized_requests_get_the_envelope_from_a_real_server() {
    let (app, _dir) = app();
    let addr = serve(app).await;
    let id10 = "b".repeat(10 * 1024);
    let (status, head, body) =
        tokio::task::spawn_blocking(move || raw_get(addr, &format!("/v1/devices/{id10}/head")))
            .await
            .unwrap();
    assert_eq!(status, 404);
    assert!(head.contains("content-type: application/json"), "{head}");
    check_envelope(&body, "unknown_device");

    let id70 = "c".repeat(70 * 1024);
    let (status, head, body) =
        tokio::task::spawn_blocking(move || raw_get(addr, &format!("/v1/devices/{id70}/head")))
            .await
            .unwrap();
    assert_eq!(status, 414);
    assert!(head.contains("content-type: application/json"), "{head}");
    check_envelope(&body, "uri_too_long");

    // The server still serves afterwards.
    let (status, _, body) = tokio::task::spawn_blocking(move || raw_get(addr, "/healthz"))
        .await
        .unwrap();
    assert_eq!(status, 200, "{body}");
}
