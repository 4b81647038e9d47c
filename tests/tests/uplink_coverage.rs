//! `eds sync` out of coverage (issue #11): a robot that starts its uplink with no cloud in
//! reach keeps waiting (`--watch`) or waits up to `--give-up-after-s` (`--once`) and syncs
//! when the link comes; a link-state file naming an unknown profile, or a link at 1 bit/s, is
//! a state shown by `eds sync status`, never an exit; a cut in the middle of record batches
//! does not make the cloud store a batch twice; a connection refused before a byte left is not
//! counted as bytes lost.
//!
//! Real processes throughout: `eds mission synthetic`, `eds sync`, `eds ledger append`,
//! `eds-cloud serve` on a local WORM store, the link simulator on 127.0.0.1.

use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use eds_tests::bin;
use eds_tests::ingest::*;
use eds_tests::linksim::{LinkConfig, LinkSim, Schedule};
use serde_json::Value;

struct Robot {
    _tmp: tempfile::TempDir,
    dir: PathBuf,
    db: PathBuf,
    key: PathBuf,
    device: String,
    cloud: Cloud,
}

/// A recorded mission (`hours`, no reports unless asked) and a cloud that knows the device.
fn robot(tag: &str, hours: &str, reports: &str) -> Robot {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().to_owned();
    let key = dir.join("device.key");
    let pubkey = keygen(&key);
    let device = unique_name(tag);
    let db = dir.join("ledger");
    let out = Command::new(bin("eds"))
        .args(["mission", "synthetic", "--db"])
        .arg(&db)
        .arg("--key")
        .arg(&key)
        .args([
            "--device-id",
            &device,
            "--hours",
            hours,
            "--reports",
            reports,
        ])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let config = write_config(
        &dir.join("cloud.toml"),
        &dir.join("cloud.key"),
        &local_store(&dir.join("store")),
        &[(&device, &pubkey)],
        "",
    );
    let cloud = Cloud::start(&config, &dir.join("cloud.log"));
    Robot {
        _tmp: tmp,
        dir,
        db,
        key,
        device,
        cloud,
    }
}

impl Robot {
    fn ledger_len(&self) -> u64 {
        let out = Command::new(bin("eds"))
            .args(["ledger", "head", "--db"])
            .arg(&self.db)
            .output()
            .unwrap();
        let text = String::from_utf8_lossy(&out.stdout);
        text.lines()
            .find_map(|l| l.strip_prefix("sequence "))
            .and_then(|n| n.trim().parse::<u64>().ok())
            .map(|s| s + 1)
            .unwrap_or_else(|| panic!("eds ledger head: {text}"))
    }

    fn cloud_records(&self) -> u64 {
        cloud_head(&self.cloud.url, &self.device).map_or(0, |h| h["records"].as_u64().unwrap())
    }

    /// Waits until the cloud holds `n` records.
    fn wait_cloud(&self, n: u64, secs: u64) {
        let deadline = Instant::now() + Duration::from_secs(secs);
        while self.cloud_records() < n {
            assert!(
                Instant::now() < deadline,
                "the cloud holds {} of {n} records after {secs} s",
                self.cloud_records()
            );
            std::thread::sleep(Duration::from_millis(200));
        }
    }

    fn status(&self) -> Value {
        let out = Command::new(bin("eds"))
            .args(["sync", "status", "--json", "--db"])
            .arg(&self.db)
            .output()
            .unwrap();
        serde_json::from_slice(&out.stdout).unwrap()
    }

    fn sync(&self, url: &str, args: &[&str]) -> Command {
        let mut cmd = Command::new(bin("eds"));
        cmd.args(["sync", "--db"])
            .arg(&self.db)
            .args(["--url", url, "--key"])
            .arg(&self.key)
            .args(args);
        cmd
    }

    fn duplicates_at_cloud(&self) -> u64 {
        let (_, body) = http_get(&format!("{}/metrics", self.cloud.url));
        let text = String::from_utf8_lossy(&body);
        text.lines()
            .find_map(|l| l.strip_prefix("eds_records_duplicate_total "))
            .map_or(0, |v| v.trim().parse::<f64>().unwrap() as u64)
    }
}

/// Waits for `pred` on the sync's state file.
fn wait_status(robot: &Robot, secs: u64, what: &str, pred: impl Fn(&Value) -> bool) -> Value {
    let deadline = Instant::now() + Duration::from_secs(secs);
    loop {
        let s = robot.status();
        if pred(&s) {
            return s;
        }
        assert!(Instant::now() < deadline, "{what}: {s:#}");
        std::thread::sleep(Duration::from_millis(100));
    }
}

fn stop(mut child: Child) -> (i32, String) {
    // SIGTERM: the watching sync finishes what is in flight and saves its state.
    unsafe_kill_term(child.id());
    let out = wait_output(&mut child, 30);
    (out.0, out.1)
}

fn unsafe_kill_term(pid: u32) {
    let _ = Command::new("kill")
        .args(["-TERM", &pid.to_string()])
        .status();
}

/// Waits for the sync to exit: its exit code and what it printed on stderr.
fn wait_output(child: &mut Child, secs: u64) -> (i32, String) {
    let deadline = Instant::now() + Duration::from_secs(secs);
    loop {
        if let Some(status) = child.try_wait().unwrap() {
            let err = std::fs::read_to_string(stderr_path(child.id())).unwrap_or_default();
            return (status.code().unwrap_or(-1), err);
        }
        if Instant::now() > deadline {
            let _ = child.kill();
            panic!("eds sync did not exit within {secs} s");
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// Where a spawned sync's stderr goes (a file, so a long run never blocks on a full pipe).
fn stderr_path(pid: u32) -> PathBuf {
    std::env::temp_dir().join(format!("eds-uplink-coverage-{pid}.err"))
}

fn spawn(cmd: &mut Command, stdout: Stdio) -> Child {
    let tmp = std::env::temp_dir().join(format!("eds-uplink-coverage-{}", unique_name("s")));
    let err = std::fs::File::create(&tmp).unwrap();
    let child = cmd
        .stdout(stdout)
        .stderr(err)
        .spawn()
        .expect("start eds sync");
    std::fs::rename(&tmp, stderr_path(child.id())).unwrap();
    child
}

fn quiet(mut cmd: Command) -> Child {
    spawn(&mut cmd, Stdio::null())
}

#[test]
fn watch_started_out_of_coverage_waits_and_syncs_when_the_link_comes() {
    let robot = robot("cover-watch", "0.1", "0");
    let len = robot.ledger_len();
    // The cloud sits behind a link that is down: connections are reset.
    let link = LinkSim::start(
        robot.cloud.url.trim_start_matches("http://"),
        LinkConfig::default(),
    )
    .unwrap();
    link.set_link_up(false);
    let child = quiet(robot.sync(&link.url(), &["--link", "vdes-ter", "--watch"]));
    let s = wait_status(&robot, 20, "the status names the wait", |s| {
        s["waiting"]
            .as_str()
            .is_some_and(|w| w.contains("does not answer"))
    });
    assert_eq!(s["cloud_records"], 0, "{s:#}");
    std::thread::sleep(Duration::from_secs(2));
    assert_eq!(robot.cloud_records(), 0);
    link.set_link_up(true);
    robot.wait_cloud(len, 120);
    let (code, err) = stop(child);
    assert_eq!(code, 0, "{err}");
    assert!(err.contains("retrying the head request"), "{err}");
}

#[test]
fn once_waits_up_to_give_up_after_for_the_cloud() {
    let robot = robot("cover-once", "0.05", "0");
    let len = robot.ledger_len();
    // Nothing listens at first: every connection is refused before a byte leaves.
    let port = dead_port();
    let url = format!("http://127.0.0.1:{port}");
    let started = Instant::now();
    let (code, err) = {
        let mut child = quiet(robot.sync(&url, &["--link", "ethernet", "--give-up-after-s", "2"]));
        wait_output(&mut child, 60)
    };
    assert_eq!(code, 2, "{err}");
    assert!(
        started.elapsed() >= Duration::from_secs(2),
        "gave up after {:?}",
        started.elapsed()
    );
    assert!(
        err.contains("gave up") && err.contains("does not answer"),
        "{err}"
    );

    // Now the cloud comes into reach 2 s after the start: `--once` waits and completes, and the
    // refused connections cost no bytes.
    let mut child = spawn(
        &mut robot.sync(
            &url,
            &["--link", "ethernet", "--give-up-after-s", "60", "--json"],
        ),
        Stdio::piped(),
    );
    std::thread::sleep(Duration::from_secs(2));
    let cloud_addr = robot.cloud.url.trim_start_matches("http://").to_owned();
    let _link = LinkSim::start_on(("127.0.0.1", port), cloud_addr, LinkConfig::default()).unwrap();
    let (code, err) = wait_output(&mut child, 120);
    let mut out = String::new();
    use std::io::Read;
    child
        .stdout
        .take()
        .unwrap()
        .read_to_string(&mut out)
        .unwrap();
    assert_eq!(code, 0, "{out}\n{err}");
    let report: Value = serde_json::from_str(out.trim()).unwrap();
    assert_eq!(report["complete"], true, "{report:#}");
    assert_eq!(report["cloud_records"], len, "{report:#}");
    for (class, c) in report["classes"].as_object().unwrap() {
        assert_eq!(c["bytes_failed"], 0, "{class}: {report:#}");
    }
}

#[test]
fn an_unknown_link_name_or_a_1_bps_link_mid_run_is_a_state_not_an_exit() {
    let robot = robot("cover-unknown", "0.05", "0");
    let link_file = robot.dir.join("link");
    std::fs::write(&link_file, "ethernet\n").unwrap();
    let mut child = quiet(robot.sync(
        &robot.cloud.url,
        &[
            "--link-file",
            link_file.to_str().unwrap(),
            "--watch",
            "--progress-s",
            "0.2",
        ],
    ));
    let len = robot.ledger_len();
    robot.wait_cloud(len, 60);

    // The router names a link this build does not know.
    std::fs::write(&link_file, "warp-drive\n").unwrap();
    wait_status(&robot, 20, "the unknown link is shown", |s| {
        s["link"].as_str().is_some_and(|l| l.contains("warp-drive"))
    });
    append(&robot.db, &robot.key, &robot.device, "note", &[], None);
    std::thread::sleep(Duration::from_secs(1));
    assert!(child.try_wait().unwrap().is_none(), "eds sync exited");
    assert_eq!(robot.cloud_records(), len);

    // A link at 1 bit/s: nothing useful goes, nothing breaks.
    std::fs::write(&link_file, "link = \"vdes-ter\"\nrate_bps = 1\n").unwrap();
    std::thread::sleep(Duration::from_secs(2));
    assert!(
        child.try_wait().unwrap().is_none(),
        "eds sync exited at 1 bit/s"
    );

    // A known link again: the new record goes.
    std::fs::write(&link_file, "ethernet\n").unwrap();
    robot.wait_cloud(len + 1, 60);
    let (code, err) = stop(child);
    assert_eq!(code, 0, "{err}");
}

#[test]
fn a_cut_in_the_middle_of_record_batches_stores_no_batch_twice() {
    let robot = robot("cover-cuts", "0.5", "0");
    let len = robot.ledger_len();
    // 20 kB/s with 150 ms each way, cut for 1 s every 3 s: batches are cut mid-flight.
    let link = LinkSim::start(
        robot.cloud.url.trim_start_matches("http://"),
        LinkConfig {
            latency: Duration::from_millis(150),
            schedule: Schedule::Periodic {
                up: Duration::from_secs(3),
                down: Duration::from_secs(1),
            },
            ..LinkConfig::shaped(20_000)
        },
    )
    .unwrap();
    let profiles = robot.dir.join("profiles.toml");
    std::fs::write(
        &profiles,
        "[profiles.vdes-ter]\nrate_bps = 400000\neffective_factor = 0.4\nchannel_share = 1\n",
    )
    .unwrap();
    let mut child = quiet(robot.sync(
        &link.url(),
        &[
            "--link",
            "vdes-ter",
            "--profiles",
            profiles.to_str().unwrap(),
            "--give-up-after-s",
            "120",
        ],
    ));
    let (code, err) = wait_output(&mut child, 600);
    assert_eq!(code, 0, "{err}");
    assert_eq!(robot.cloud_records(), len);
    let cuts = link.stats().cuts;
    let dups = robot.duplicates_at_cloud();
    eprintln!("{len} records, {cuts} cuts, {dups} duplicates at the cloud");
    assert!(cuts >= 2, "the link was cut {cuts} times");
    // A batch on this link holds about 25 records: a whole batch sent again would show.
    assert!(
        dups < 25,
        "{dups} duplicate records at the cloud over {cuts} cuts"
    );
}
