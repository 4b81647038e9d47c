//! Support shared by the integration tests that need real services (moto for S3 + SQS,
//! Mosquitto for MQTT). `services()` starts them once per test binary through
//! `infra/services.sh start` (which installs what is missing); when they cannot be started the
//! calling test fails, it is never skipped.
#![allow(dead_code)]

use std::path::PathBuf;
use std::process::Command;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::OnceLock;
use std::time::{SystemTime, UNIX_EPOCH};

use eds_cloud::config::S3Config;

/// Where the services answer.
#[derive(Debug, Clone)]
pub struct Services {
    /// moto server (S3 and SQS endpoint), e.g. `http://127.0.0.1:5055`.
    pub moto_url: String,
    /// MQTT broker host.
    pub mqtt_host: String,
    /// MQTT broker port.
    pub mqtt_port: u16,
}

/// The workspace root (this crate's parent directory).
pub fn workspace_root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("the crate lives in the workspace")
        .to_path_buf()
}

fn run_services(arg: &str) -> String {
    let script = workspace_root().join("infra/services.sh");
    let out = Command::new("bash")
        .arg(&script)
        .arg(arg)
        .current_dir(workspace_root())
        .output()
        .unwrap_or_else(|e| panic!("running bash {} {arg}: {e}", script.display()));
    assert!(
        out.status.success(),
        "`bash {} {arg}` failed ({}); the tests need these services.\nstdout:\n{}\nstderr:\n{}",
        script.display(),
        out.status,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).expect("services.sh prints UTF-8")
}

/// Starts moto and Mosquitto (once per test binary) and returns their addresses. Panics when
/// they cannot be started. Also sets `AWS_ACCESS_KEY_ID`, `AWS_SECRET_ACCESS_KEY` and
/// `AWS_REGION` to test values when they are unset (moto accepts any credentials).
pub fn services() -> &'static Services {
    static SERVICES: OnceLock<Services> = OnceLock::new();
    SERVICES.get_or_init(|| {
        for (k, v) in [
            ("AWS_ACCESS_KEY_ID", "testing"),
            ("AWS_SECRET_ACCESS_KEY", "testing"),
            ("AWS_REGION", "us-east-1"),
        ] {
            if std::env::var_os(k).is_none() {
                std::env::set_var(k, v);
            }
        }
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
            mqtt_port: get("EDS_MQTT_PORT")
                .parse()
                .expect("EDS_MQTT_PORT is a port number"),
        }
    })
}

/// A name no other test (in this or an earlier run against the same long-lived moto server)
/// uses: `tag` plus process id, a counter and the time, lower-case, at most 63 characters, as
/// S3 bucket names must be.
pub fn unique_name(tag: &str) -> String {
    static COUNTER: AtomicU64 = AtomicU64::new(0);
    let n = COUNTER.fetch_add(1, Ordering::Relaxed);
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
    let tag = tag.trim_matches('-');
    let tag = if tag.is_empty() { "eds" } else { tag };
    format!("{tag}-{}-{n}-{:x}", std::process::id(), nanos % (1 << 40))
}

/// An S3 configuration for the moto server with `create_bucket = true`, 1 day of retention and
/// a fresh bucket: the bucket name is [`unique_name`]`(bucket)`, read it from the result.
pub fn s3_config(bucket: &str) -> S3Config {
    let s = services();
    S3Config {
        bucket: unique_name(bucket),
        endpoint: Some(s.moto_url.clone()),
        region: "us-east-1".into(),
        force_path_style: true,
        retention_days: 1,
        create_bucket: true,
    }
}

/// A plain S3 client for the same endpoint, for what the store must not do itself (inspect
/// Object Lock headers, attempt deletes and overwrites).
pub async fn raw_s3_client(cfg: &S3Config) -> aws_sdk_s3::Client {
    services();
    let mut loader = aws_config::defaults(aws_config::BehaviorVersion::latest())
        .region(aws_config::Region::new(cfg.region.clone()))
        .http_client(eds_cloud::aws_http::https_client());
    if let Some(endpoint) = &cfg.endpoint {
        loader = loader.endpoint_url(endpoint);
    }
    let shared = loader.load().await;
    aws_sdk_s3::Client::from_conf(
        aws_sdk_s3::config::Builder::from(&shared)
            .force_path_style(cfg.force_path_style)
            .build(),
    )
}
