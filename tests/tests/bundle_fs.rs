//! `eds-verify` on bundles whose entries are not what they should be: FIFOs, symbolic links
//! (to `/dev/zero`, to files outside the bundle), folders and a 4 GiB sparse blob. These cannot
//! be committed as golden vectors, so each test builds the bundle in a temporary folder and
//! runs the binary as a process with a timeout: a hang fails the test instead of stalling it.
//! Also: later checkpoints given with `--checkpoint` that do not verify (exit 2).

#![cfg(unix)]

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use ed25519_dalek::SigningKey;
use eds_tests::vectors::{
    checkpoint, drafts, schedule, sign_chain, write_bundle, DEVICE, K1_SEED, K2_SEED, KX_SEED,
};

const TIMEOUT: Duration = Duration::from_secs(60);

fn hexkey(seed: [u8; 32]) -> String {
    hex::encode(SigningKey::from_bytes(&seed).verifying_key().as_bytes())
}

/// The valid 5-record bundle in `tmp/bundle`.
fn valid_bundle(tmp: &Path) -> PathBuf {
    let d = drafts(DEVICE);
    let chain = sign_chain(&d, &schedule);
    let raw: Vec<Vec<u8>> = chain.iter().map(|r| r.bytes.clone()).collect();
    let cp = checkpoint(DEVICE, &chain, 5, &SigningKey::from_bytes(&K2_SEED));
    let dir = tmp.join("bundle");
    write_bundle(&dir, &raw, &d, Some(&cp));
    dir
}

/// Path of the blob of record 0 (mission.json) and of record 1's report.json.
fn blob_path(bundle: &Path, record: usize, blob: usize) -> PathBuf {
    let d = drafts(DEVICE);
    bundle
        .join("blobs")
        .join(hex::encode(d[record].body.blobs[blob].blake3))
}

fn mkfifo(path: &Path) {
    let st = Command::new("mkfifo").arg(path).status().expect("mkfifo");
    assert!(st.success(), "mkfifo {}", path.display());
}

/// Runs `eds-verify BUNDLE --pubkey K1 --json EXTRA...` with a timeout; exit code and JSON.
fn verify(bundle: &Path, extra: &[&str]) -> (i32, serde_json::Value) {
    let mut child = Command::new(eds_tests::bin("eds-verify"))
        .arg(bundle)
        .args(["--pubkey", &hexkey(K1_SEED), "--json"])
        .args(extra)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn eds-verify");
    let start = Instant::now();
    let status = loop {
        if let Some(s) = child.try_wait().expect("wait") {
            break s;
        }
        if start.elapsed() > TIMEOUT {
            let _ = child.kill();
            let _ = child.wait();
            panic!(
                "eds-verify on {} did not finish within {TIMEOUT:?}",
                bundle.display()
            );
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    let out = child.wait_with_output().expect("output");
    let stdout = String::from_utf8_lossy(&out.stdout);
    let v = serde_json::from_str(stdout.trim())
        .unwrap_or_else(|e| panic!("{e}: {stdout} / {}", String::from_utf8_lossy(&out.stderr)));
    (status.code().unwrap_or(-1), v)
}

/// Asserts an invalid verdict with `code`, and that the message names `path`.
fn assert_invalid(got: (i32, serde_json::Value), code: &str, path: &str) -> serde_json::Value {
    let (exit, v) = got;
    assert_eq!(exit, 1, "{v}");
    assert_eq!(v["valid"], false, "{v}");
    assert_eq!(v["failure"]["code"], code, "{v}");
    let msg = v["failure"]["message"].as_str().unwrap_or_default();
    assert!(msg.contains(path), "message does not name {path}: {v}");
    v
}

#[test]
fn the_untouched_bundle_is_valid() {
    let tmp = tempfile::tempdir().unwrap();
    let b = valid_bundle(tmp.path());
    let (exit, v) = verify(&b, &[]);
    assert_eq!(exit, 0, "{v}");
}

#[test]
fn a_fifo_as_records_bin_is_refused_without_hanging() {
    let tmp = tempfile::tempdir().unwrap();
    let b = valid_bundle(tmp.path());
    std::fs::remove_file(b.join("records.bin")).unwrap();
    mkfifo(&b.join("records.bin"));
    let v = assert_invalid(verify(&b, &[]), "non_regular_file", "records.bin");
    assert_eq!(v["failure"]["index"], serde_json::Value::Null);
    assert_eq!(v["device_id"], serde_json::Value::Null, "{v}");
}

#[test]
fn a_fifo_as_checkpoint_is_refused_without_hanging() {
    let tmp = tempfile::tempdir().unwrap();
    let b = valid_bundle(tmp.path());
    std::fs::remove_file(b.join("checkpoint.txt")).unwrap();
    mkfifo(&b.join("checkpoint.txt"));
    let v = assert_invalid(verify(&b, &[]), "non_regular_file", "checkpoint.txt");
    // A checkpoint failure comes after the chain verified: the device is known.
    assert_eq!(v["device_id"], DEVICE, "{v}");
}

#[test]
fn a_fifo_as_a_blob_is_refused_at_its_record() {
    let tmp = tempfile::tempdir().unwrap();
    let b = valid_bundle(tmp.path());
    let p = blob_path(&b, 1, 1);
    std::fs::remove_file(&p).unwrap();
    mkfifo(&p);
    let name = p.file_name().unwrap().to_string_lossy().to_string();
    let v = assert_invalid(verify(&b, &[]), "non_regular_file", &name);
    assert_eq!(v["failure"]["index"], 1, "{v}");
    assert_eq!(v["failure"]["sequence"], 1, "{v}");
    assert_eq!(v["device_id"], serde_json::Value::Null, "{v}");
}

#[test]
fn symlinks_to_dev_zero_are_refused() {
    for file in ["records.bin", "checkpoint.txt"] {
        let tmp = tempfile::tempdir().unwrap();
        let b = valid_bundle(tmp.path());
        std::fs::remove_file(b.join(file)).unwrap();
        std::os::unix::fs::symlink("/dev/zero", b.join(file)).unwrap();
        assert_invalid(verify(&b, &[]), "non_regular_file", file);
    }
}

#[test]
fn a_blob_symlinked_out_of_the_bundle_is_not_followed() {
    let tmp = tempfile::tempdir().unwrap();
    let b = valid_bundle(tmp.path());
    let p = blob_path(&b, 0, 0);
    // The right content, but outside the bundle.
    let outside = tmp.path().join("outside");
    std::fs::rename(&p, &outside).unwrap();
    std::os::unix::fs::symlink(&outside, &p).unwrap();
    let v = assert_invalid(verify(&b, &[]), "non_regular_file", "symbolic link");
    assert_eq!(v["failure"]["index"], 0, "{v}");
}

#[test]
fn a_blobs_folder_symlinked_out_of_the_bundle_is_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let b = valid_bundle(tmp.path());
    let outside = tmp.path().join("blobs-elsewhere");
    std::fs::rename(b.join("blobs"), &outside).unwrap();
    std::os::unix::fs::symlink(&outside, b.join("blobs")).unwrap();
    assert_invalid(verify(&b, &[]), "non_regular_file", "blobs");
}

#[test]
fn a_folder_where_a_blob_should_be_is_invalid_not_an_error() {
    let tmp = tempfile::tempdir().unwrap();
    let b = valid_bundle(tmp.path());
    let p = blob_path(&b, 1, 0);
    std::fs::remove_file(&p).unwrap();
    std::fs::create_dir(&p).unwrap();
    let v = assert_invalid(verify(&b, &[]), "non_regular_file", "directory");
    assert_eq!(v["failure"]["index"], 1, "{v}");
}

#[test]
fn a_fifo_among_unknown_files_is_reported_not_opened() {
    let tmp = tempfile::tempdir().unwrap();
    let b = valid_bundle(tmp.path());
    mkfifo(&b.join("extra.pipe"));
    assert_invalid(verify(&b, &[]), "unknown_file", "extra.pipe");
    let tmp = tempfile::tempdir().unwrap();
    let b = valid_bundle(tmp.path());
    std::fs::remove_file(b.join("manifest.json")).unwrap();
    mkfifo(&b.join("manifest.json"));
    assert_invalid(verify(&b, &[]), "non_regular_file", "manifest.json");
}

#[test]
fn a_4_gib_sparse_blob_of_the_wrong_length_is_a_length_mismatch() {
    let tmp = tempfile::tempdir().unwrap();
    let b = valid_bundle(tmp.path());
    let p = blob_path(&b, 1, 1);
    let f = std::fs::OpenOptions::new().write(true).open(&p).unwrap();
    f.set_len(4 << 30).unwrap();
    drop(f);
    let (exit, v) = verify(&b, &[]);
    assert_eq!(exit, 1, "{v}");
    assert_eq!(v["failure"]["code"], "blob_length_mismatch", "{v}");
    assert_eq!(v["failure"]["index"], 1, "{v}");
}

#[test]
fn a_later_checkpoint_that_does_not_verify_means_the_run_cannot_conclude() {
    let tmp = tempfile::tempdir().unwrap();
    let b = valid_bundle(tmp.path());
    let d = drafts(DEVICE);
    let chain = sign_chain(&d, &schedule);
    // Signed by a key neither trusted nor of the chain.
    let forged = tmp.path().join("forged.txt");
    std::fs::write(
        &forged,
        checkpoint(DEVICE, &chain, 5, &SigningKey::from_bytes(&KX_SEED)),
    )
    .unwrap();
    let (exit, v) = verify(&b, &["--checkpoint", forged.to_str().unwrap()]);
    assert_eq!(exit, 2, "{v}");
    assert!(v["error"].as_str().unwrap().contains("forged.txt"), "{v}");
    // Validly signed by the device, but the witness key given did not sign it.
    let plain = tmp.path().join("plain.txt");
    std::fs::write(
        &plain,
        checkpoint(DEVICE, &chain, 5, &SigningKey::from_bytes(&K2_SEED)),
    )
    .unwrap();
    let (exit, v) = verify(&b, &["--checkpoint", plain.to_str().unwrap()]);
    assert_eq!(exit, 0, "{v}");
    assert_eq!(v["later_checkpoint_sizes"], serde_json::json!([5]), "{v}");
    let (exit, v) = verify(
        &b,
        &[
            "--checkpoint",
            plain.to_str().unwrap(),
            "--witness-key",
            &hexkey([0x0c; 32]),
        ],
    );
    assert_eq!(exit, 2, "{v}");
    assert!(v["error"].as_str().unwrap().contains("witness"), "{v}");
    // A FIFO given as --checkpoint is refused, not opened.
    let fifo = tmp.path().join("cp.pipe");
    mkfifo(&fifo);
    let (exit, v) = verify(&b, &["--checkpoint", fifo.to_str().unwrap()]);
    assert_eq!(exit, 2, "{v}");
}
