//! Flag sinks are checked at start and on `/readyz` (against moto's SQS): a missing or
//! non-FIFO queue stops `eds-cloud` from starting, with an error naming the queue; an SQS that
//! does not answer lets it start but keeps `/readyz` not ready, with the reason.

mod common;

use aws_sdk_sqs::types::QueueAttributeName;
use axum::body::Body;
use axum::http::{Request, StatusCode};
use eds_cloud::config::{Config, SqsConfig};
use eds_cloud::flags::{FlagSink, SinkError, SqsSink};
use http_body_util::BodyExt;
use tower::ServiceExt;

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

async fn create_queue(client: &aws_sdk_sqs::Client, fifo: bool) -> String {
    let base = common::unique_name("eds-check");
    let mut req = client.create_queue();
    if fifo {
        req = req
            .queue_name(format!("{base}.fifo"))
            .attributes(QueueAttributeName::FifoQueue, "true");
    } else {
        req = req.queue_name(base);
    }
    req.send()
        .await
        .expect("create a queue in moto")
        .queue_url()
        .expect("queue url")
        .to_owned()
}

async fn sink(endpoint: &str, queue_url: &str) -> SqsSink {
    SqsSink::new(&SqsConfig {
        queue_url: queue_url.into(),
        endpoint: Some(endpoint.into()),
        region: "us-east-1".into(),
    })
    .await
}

/// A configuration with a local store in `dir` and the given SQS queue.
fn config(dir: &std::path::Path, endpoint: &str, queue_url: &str) -> Config {
    Config::parse(&format!(
        "cloud_key = {:?}\n[store]\nkind = \"local\"\ndir = {:?}\n\n[flags.sqs]\nqueue_url = {queue_url:?}\nendpoint = {endpoint:?}\nregion = \"us-east-1\"\n",
        dir.join("cloud.key"),
        dir.join("store"),
    ))
    .unwrap()
}

#[tokio::test(flavor = "multi_thread")]
async fn sqs_check_accepts_fifo_and_rejects_missing_and_standard_queues() {
    let moto = common::services().moto_url.clone();
    let client = sqs_client(&moto);
    let fifo = create_queue(&client, true).await;
    sink(&moto, &fifo)
        .await
        .check()
        .await
        .expect("a FIFO queue");

    let standard = create_queue(&client, false).await;
    let err = sink(&moto, &standard).await.check().await.unwrap_err();
    assert!(matches!(err, SinkError::Rejected(_)), "{err:?}");
    let text = err.to_string();
    assert!(
        text.contains(&standard) && text.contains("not a FIFO queue"),
        "{text}"
    );

    let missing = format!("{moto}/123456789012/{}.fifo", common::unique_name("nope"));
    let err = sink(&moto, &missing).await.check().await.unwrap_err();
    assert!(matches!(err, SinkError::Rejected(_)), "{err:?}");
    let text = err.to_string();
    assert!(
        text.contains(&missing) && text.contains("does not exist"),
        "{text}"
    );

    // Nothing listens there: an outage, not a misconfiguration.
    let dead = "http://127.0.0.1:9";
    let err = sink(dead, &format!("{dead}/123456789012/q.fifo"))
        .await
        .check()
        .await
        .unwrap_err();
    assert!(err.is_retriable(), "{err:?}");
}

#[tokio::test(flavor = "multi_thread")]
async fn start_fails_fast_on_a_missing_or_standard_queue() {
    let moto = common::services().moto_url.clone();
    let client = sqs_client(&moto);
    let dir = tempfile::tempdir().unwrap();
    let missing = format!("{moto}/123456789012/{}.fifo", common::unique_name("nope"));
    let standard = create_queue(&client, false).await;
    for url in [missing, standard] {
        let started = std::time::Instant::now();
        let err = eds_cloud::server::build(&config(dir.path(), &moto, &url))
            .await
            .expect_err("a misconfigured queue must stop the start");
        let text = format!("{err:#}");
        assert!(text.contains(&url), "{text}");
        assert!(started.elapsed() < std::time::Duration::from_secs(5));
    }
    let fifo = create_queue(&client, true).await;
    let service = eds_cloud::server::build(&config(dir.path(), &moto, &fifo))
        .await
        .expect("a FIFO queue");
    let (status, body) = readyz(service.state).await;
    assert_eq!(status, StatusCode::OK, "{body}");
}

async fn readyz(state: eds_cloud::api::AppState) -> (StatusCode, serde_json::Value) {
    let resp = eds_cloud::api::app(state)
        .oneshot(Request::get("/readyz").body(Body::empty()).unwrap())
        .await
        .unwrap();
    let status = resp.status();
    let bytes = resp.into_body().collect().await.unwrap().to_bytes();
    (status, serde_json::from_slice(&bytes).unwrap())
}

#[tokio::test(flavor = "multi_thread")]
async fn an_unreachable_queue_starts_but_is_not_ready() {
    common::services();
    let dir = tempfile::tempdir().unwrap();
    let dead = "http://127.0.0.1:9";
    let service = eds_cloud::server::build(&config(
        dir.path(),
        dead,
        &format!("{dead}/123456789012/q.fifo"),
    ))
    .await
    .expect("an outage does not stop the start");
    let (status, body) = readyz(service.state).await;
    assert_eq!(status, StatusCode::SERVICE_UNAVAILABLE, "{body}");
    assert_eq!(body["error"]["code"], "sink_unavailable", "{body}");
    let message = body["error"]["message"].as_str().unwrap();
    assert!(message.contains("sqs"), "{message}");
}

/// `eds-cloud serve` with an endpoint override (moto) but no credentials in its environment.
fn serve_without_credentials(store_and_flags: &str) -> (std::time::Duration, Option<i32>, String) {
    let dir = tempfile::tempdir().unwrap();
    let config = dir.path().join("cloud.toml");
    std::fs::write(
        &config,
        format!(
            "listen = \"127.0.0.1:0\"\ncloud_key = {:?}\n{}",
            dir.path().join("cloud.key"),
            store_and_flags.replace("{DIR}", &dir.path().display().to_string())
        ),
    )
    .unwrap();
    let mut cmd = std::process::Command::new(env!("CARGO_BIN_EXE_eds-cloud"));
    cmd.args(["serve", "--config"]).arg(&config);
    // A clean environment, not "this one minus AWS_*": another test of this binary calls
    // `common::services()`, which sets AWS_ACCESS_KEY_ID in this process, and could do so
    // between a scan of the variables and the spawn. With credentials inherited, `serve`
    // would start for real and never exit.
    cmd.env_clear();
    if let Some(path) = std::env::var_os("PATH") {
        cmd.env("PATH", path);
    }
    cmd.env("HOME", dir.path());
    cmd.stdout(std::process::Stdio::null());
    cmd.stderr(std::process::Stdio::piped());
    let started = std::time::Instant::now();
    let mut child = cmd.spawn().unwrap();
    // Never hang the suite: a serve that did not refuse within a minute is a failure.
    let status = loop {
        if let Some(status) = child.try_wait().unwrap() {
            break status;
        }
        if started.elapsed() > std::time::Duration::from_secs(60) {
            let _ = child.kill();
            let _ = child.wait();
            panic!("eds-cloud serve without credentials did not exit within 60 s");
        }
        std::thread::sleep(std::time::Duration::from_millis(20));
    };
    let mut stderr = String::new();
    std::io::Read::read_to_string(&mut child.stderr.take().unwrap(), &mut stderr).unwrap();
    (started.elapsed(), status.code(), stderr)
}

#[test]
fn an_endpoint_without_credentials_fails_at_once_and_says_why() {
    let s3 = "[store]\nkind = \"s3\"\nbucket = \"eds-nocreds\"\nendpoint = \"http://127.0.0.1:5055\"\nregion = \"us-east-1\"\nforce_path_style = true\ncreate_bucket = true\n";
    let sqs = "[store]\nkind = \"local\"\ndir = \"{DIR}/store\"\n\n[flags.sqs]\nqueue_url = \"http://127.0.0.1:5055/123456789012/q.fifo\"\nendpoint = \"http://127.0.0.1:5055\"\nregion = \"us-east-1\"\n";
    for cfg in [s3, sqs] {
        let (took, code, stderr) = serve_without_credentials(cfg);
        assert_eq!(code, Some(2), "{stderr}");
        assert!(
            stderr.contains("AWS_ACCESS_KEY_ID") && stderr.contains("http://127.0.0.1:5055"),
            "{stderr}"
        );
        // It must not wait out the IMDS timeouts; printed, not asserted (no timing assertions).
        eprintln!("refused after {took:?}");
    }
}
