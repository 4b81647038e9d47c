//! The `eds` command line: output contracts and exit codes.

use std::path::Path;
use std::process::{Command, Output};

fn eds(args: &[&str], cwd: &Path) -> Output {
    Command::new(env!("CARGO_BIN_EXE_eds"))
        .args(args)
        .current_dir(cwd)
        .output()
        .expect("run eds")
}

fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

/// Value of the line `<name> <value>` in `text`.
fn field(text: &str, name: &str) -> String {
    text.lines()
        .find_map(|l| l.strip_prefix(name).and_then(|r| r.strip_prefix(' ')))
        .unwrap_or_else(|| panic!("no {name} line in {text:?}"))
        .to_owned()
}

#[test]
fn keygen_append_head_show_verify_export() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let o = eds(&["keygen", "--out", "k1"], d);
    assert!(o.status.success());
    let pk = field(&stdout(&o), "public_key");
    assert_eq!(pk.len(), 64);
    assert_eq!(field(&stdout(&o), "key_id").len(), 32);
    assert_eq!(eds(&["keygen", "--out", "k1"], d).status.code(), Some(2));
    assert!(eds(&["keygen", "--out", "k2"], d).status.success());
    std::fs::write(d.join("report.json"), b"{\"ok\":true}").unwrap();
    std::fs::write(d.join("heatmap.png"), b"\x89PNG").unwrap();
    std::fs::write(d.join("model.ifc"), b"ISO-10303-21;").unwrap();

    let base = [
        "ledger",
        "append",
        "--db",
        "db",
        "--key",
        "k1",
        "--device-id",
        "dev-1",
    ];
    let mut args = base.to_vec();
    args.extend([
        "--kind",
        "report",
        "--blob",
        "report.json",
        "--blob",
        "heatmap.png",
        "--reference-model",
        "model.ifc",
        "--sensor-serial",
        "SN-1",
    ]);
    let o = eds(&args, d);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(field(&stdout(&o), "sequence"), "0");
    let h0 = field(&stdout(&o), "record_hash");

    let o = eds(&["ledger", "show", "--db", "db", "--seq", "0"], d);
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["record_hash"], h0.as_str());
    assert_eq!(v["kind"], "report");
    assert_eq!(v["blobs"][0]["name"], "heatmap.png");
    assert_eq!(v["blobs"][0]["media_type"], "image/png");
    assert_eq!(v["blobs"][1]["media_type"], "application/json");
    assert_eq!(v["reference_model"]["name"], "model.ifc");
    assert_eq!(
        v["reference_model"]["blake3"],
        blake3::hash(b"ISO-10303-21;").to_hex().as_str()
    );
    assert_eq!(
        v["software_version"],
        concat!("eds/", env!("CARGO_PKG_VERSION"))
    );

    let rot = [
        "ledger",
        "rotate-key",
        "--db",
        "db",
        "--key",
        "k1",
        "--new-key",
        "k2",
        "--device-id",
        "dev-1",
    ];
    assert!(eds(&rot, d).status.success());
    let mut args = base.to_vec();
    args.extend(["--kind", "note"]);
    assert_eq!(
        eds(&args, d).status.code(),
        Some(2),
        "old key after rotation"
    );
    args[5] = "k2";
    let o = eds(&args, d);
    assert!(o.status.success());
    let h2 = field(&stdout(&o), "record_hash");

    let o = eds(&["ledger", "head", "--db", "db"], d);
    assert_eq!(field(&stdout(&o), "sequence"), "2");
    assert_eq!(field(&stdout(&o), "record_hash"), h2);

    let o = eds(&["ledger", "verify", "--db", "db"], d);
    assert_eq!(o.status.code(), Some(0));
    assert_eq!(stdout(&o).trim(), format!("valid: 3 records, head 2 {h2}"));
    let o = eds(&["ledger", "verify", "--db", "db", "--pubkey", &pk], d);
    assert_eq!(o.status.code(), Some(0));
    let k2 = std::fs::read_to_string(d.join("k2.pub")).unwrap();
    let o = eds(
        &["ledger", "verify", "--db", "db", "--pubkey", k2.trim()],
        d,
    );
    assert_eq!(o.status.code(), Some(1));
    assert!(
        stdout(&o).starts_with("invalid: unknown_key"),
        "{}",
        stdout(&o)
    );

    let o = eds(&["ledger", "export", "--db", "db", "--out", "bundle"], d);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(d.join("bundle/records.bin").is_file());
    assert!(d.join("bundle/checkpoint.txt").is_file());

    assert_eq!(
        eds(&["ledger", "head", "--db", "missing"], d).status.code(),
        Some(2)
    );
    assert!(!d.join("missing").exists());
    assert_eq!(eds(&["ledger", "bogus"], d).status.code(), Some(2));
}

#[test]
fn stress_prints_acks_after_each_append() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    assert!(eds(&["keygen", "--out", "k"], d).status.success());
    let args = [
        "ledger",
        "stress",
        "--db",
        "db",
        "--key",
        "k",
        "--device-id",
        "s-1",
        "--batch",
        "7",
        "--blob-bytes",
        "10",
        "--max-records",
        "20",
    ];
    let o = eds(&args, d);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let lines: Vec<String> = stdout(&o).lines().map(str::to_owned).collect();
    assert_eq!(lines.len(), 21); // three batches of 7
    assert!(lines[20].starts_with("acked 20 "));
    let o = eds(&["ledger", "verify", "--db", "db"], d);
    assert!(
        stdout(&o).starts_with("valid: 21 records"),
        "{}",
        stdout(&o)
    );
}
