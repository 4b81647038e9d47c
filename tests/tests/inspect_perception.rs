//! `eds inspect scan` with the perception step (`[camera]`, `[inference]`), through the CLI:
//! the seed's example configuration runs; HTTP inference against a local server implementing
//! the seed's contract locates, attributes and writes its detections; every failure of the
//! endpoint and every bad perception setting is exit 2 naming what was wrong, nothing written;
//! the built-in model finds, classifies and locates the defects injected into a simulated scan.

use std::io::{Read, Write};
use std::net::TcpListener;
use std::path::{Path, PathBuf};
use std::process::Output;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;

use eds_tests::{bin, eds, output_text as text, shared_data};
use serde_json::Value;

fn house() -> PathBuf {
    shared_data().join("ifc/IfcOpenHouse_IFC4.ifc")
}

/// A small clean scan of IfcOpenHouse from one station 6 m in front of it; returns the scan,
/// the station and the house's centre.
fn small_scan(dir: &Path) -> (PathBuf, [f64; 3], [f64; 3]) {
    let scan = dir.join("house.ply");
    let bb = eds_inspect::ifc::load(&house()).unwrap().bbox();
    let c = bb.center();
    let station = [bb.max[0] + 6.0, c[1], c[2]];
    let out = eds(&[
        "inspect",
        "simulate",
        "--ifc",
        &house().display().to_string(),
        &format!("--station={},{},{}", station[0], station[1], station[2]),
        "--step-deg",
        "0.25",
        "--out",
        &scan.display().to_string(),
    ]);
    assert!(out.status.success(), "{}", text(&out));
    (scan, station, c)
}

/// The seed's example configuration (CLI reference), with this test's files.
fn seed_config(ifc: &Path, scan: &Path, inference: &str, extra_camera: &str) -> String {
    format!(
        "ifc_path = {:?}\nscan_path = {:?}\n\n[camera]\nfx = 525.0\nfy = 525.0\ncx = 319.5\ncy = 239.5\nwidth = 640\nheight = 480\n{extra_camera}\n[inference]\n{inference}\n\n[output]\ndir = \"out\"\n",
        ifc.display().to_string(),
        scan.display().to_string()
    )
}

fn run(dir: &Path, config: &str) -> Output {
    let path = dir.join("config.toml");
    std::fs::write(&path, config).unwrap();
    eds(&["inspect", "scan", "-c", &path.display().to_string()])
}

fn report(dir: &Path) -> Value {
    serde_json::from_slice(&std::fs::read(dir.join("out/report.json")).unwrap()).unwrap()
}

/// A one-request-at-a-time HTTP server on 127.0.0.1 answering every POST with `answer`
/// (status, body) after checking the multipart body carries both PNG parts. Returns the
/// endpoint and the count of requests served.
fn server(answer: (u16, &'static str)) -> (String, Arc<AtomicUsize>) {
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    let url = format!("http://{}/detect", listener.local_addr().unwrap());
    let served = Arc::new(AtomicUsize::new(0));
    let count = served.clone();
    std::thread::spawn(move || {
        for stream in listener.incoming() {
            let Ok(mut s) = stream else { continue };
            let mut buf = Vec::new();
            let mut chunk = [0u8; 65536];
            // Head, then the body to Content-Length.
            let (head_end, length) = loop {
                let n = s.read(&mut chunk).unwrap_or(0);
                if n == 0 {
                    break (None, 0);
                }
                buf.extend_from_slice(&chunk[..n]);
                if let Some(i) = buf.windows(4).position(|w| w == b"\r\n\r\n") {
                    let head = String::from_utf8_lossy(&buf[..i]).to_lowercase();
                    let len = head
                        .lines()
                        .find_map(|l| l.strip_prefix("content-length:"))
                        .and_then(|v| v.trim().parse::<usize>().ok())
                        .unwrap_or(0);
                    break (Some(i + 4), len);
                }
            };
            let Some(start) = head_end else { continue };
            while buf.len() < start + length {
                let n = s.read(&mut chunk).unwrap_or(0);
                if n == 0 {
                    break;
                }
                buf.extend_from_slice(&chunk[..n]);
            }
            let body = &buf[start..];
            let has = |needle: &[u8]| body.windows(needle.len()).any(|w| w == needle);
            let ok_parts = has(b"name=\"depth_map\"")
                && has(b"name=\"height_map\"")
                && has(b"\x89PNG\r\n\x1a\n");
            let (status, text) = if ok_parts { answer } else { (400, "[]") };
            count.fetch_add(1, Ordering::SeqCst);
            let _ = write!(
                s,
                "HTTP/1.1 {status} X\r\nContent-Type: application/json\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{text}",
                text.len()
            );
        }
    });
    (url, served)
}

#[test]
fn the_seed_example_config_runs_as_it_is() {
    let tmp = tempfile::tempdir().unwrap();
    let (scan, _, _) = small_scan(tmp.path());
    for mode in ["mode = \"off\" # \"off\" or \"http\"\n# endpoint = \"http://localhost:8000/infer\" # required when mode = \"http\"", "mode = \"none\""] {
        let out = run(tmp.path(), &seed_config(&house(), &scan, mode, ""));
        assert!(out.status.code().is_some_and(|c| c <= 1), "{}", text(&out));
        let r = report(tmp.path());
        assert!(r["compliant_pct"].is_number(), "{r}");
        assert_eq!(r["detections"], serde_json::json!([]));
        assert!(r["perception"].is_null());
        assert!(!tmp.path().join("out/depth_map_0.png").exists());
    }
}

#[test]
fn http_detections_are_located_attributed_and_written() {
    let tmp = tempfile::tempdir().unwrap();
    let (scan, station, centre) = small_scan(tmp.path());
    let (url, served) = server((
        200,
        r#"[{"x":300,"y":220,"w":40,"h":40,"class":"surface_void","confidence":0.9},{"x":0,"y":0,"w":4,"h":4,"class":"rebar_exposure","confidence":0.2}]"#,
    ));
    // A view by pose, and one by capture time between two poses of the pose file.
    let poses = tmp.path().join("poses.jsonl");
    let look = |from: [f64; 3]| {
        let p = eds_perceive::camera::Pose::look_at(
            eds_perceive::glam::DVec3::from_array(from),
            eds_perceive::glam::DVec3::from_array(centre),
            eds_perceive::glam::DVec3::Z,
        )
        .unwrap();
        let q = p.rotation;
        format!(
            "\"position\": {:?}, \"rotation_xyzw\": [{}, {}, {}, {}]",
            from, q.x, q.y, q.z, q.w
        )
    };
    std::fs::write(
        &poses,
        format!(
            "{{\"t\": 10.0, {}}}\n{{\"t\": 10.1, {}}}\n",
            look(station),
            look([station[0], station[1] + 0.05, station[2]])
        ),
    )
    .unwrap();
    let camera = format!(
        "views = [{{ position = {station:?}, look_at = {centre:?} }}, {{ time_s = 10.05 }}, {{ time_s = 99.0 }}]\nposes_path = \"poses.jsonl\"\n"
    );
    let inference = format!("mode = \"http\"\nendpoint = {url:?}");
    let out = run(
        tmp.path(),
        &seed_config(&house(), &scan, &inference, &camera),
    );
    assert_eq!(out.status.code(), Some(0), "{}", text(&out));
    assert_eq!(
        served.load(Ordering::SeqCst),
        2,
        "one POST per view with a pose"
    );
    let r = report(tmp.path());
    let p = &r["perception"];
    assert_eq!(p["backend"], "http", "{p}");
    assert_eq!(p["views"].as_array().unwrap().len(), 3, "{p}");
    assert_eq!(p["views"][1]["pose_lookup"]["kind"], "interpolated", "{p}");
    assert_eq!(p["views"][2]["pose_lookup"]["kind"], "future", "{p}");
    assert_eq!(p["views"][2]["projected"], false, "{p}");
    let warnings = r["warnings"].to_string();
    assert!(warnings.contains("view_without_pose"), "{warnings}");
    // The low-confidence box is dropped; the other comes back once per projected view.
    let dets = r["detections"].as_array().unwrap();
    assert_eq!(dets.len(), 2, "{}", r["detections"]);
    let d = &dets[0];
    assert_eq!(d["class"], "surface_void");
    assert_eq!(d["map"], "depth");
    assert_eq!(d["view"], 0);
    assert_eq!(d["pose"]["kind"], "given");
    assert_eq!(d["location"]["kind"], "located", "{d}");
    let pos: Vec<f64> = serde_json::from_value(d["position"].clone()).unwrap();
    // On the house's face toward the station: in front of the centre, not at 2 m from the
    // camera (the seed's fallback depth).
    let depth = d["location"]["depth_m"].as_f64().unwrap();
    assert!(depth > 3.0 && depth < 10.0, "{d}");
    assert!(pos[0] > centre[0] && pos[0] < station[0], "{d}");
    assert!(
        d["element"].is_string(),
        "attributed to a design element: {d}"
    );
    assert!(d["element_distance_mm"].as_f64().unwrap() < 100.0, "{d}");
    assert_eq!(dets[1]["pose"]["kind"], "interpolated");
    // points.json carries the seed's detections list; the maps are PNGs of the camera's size.
    let points: Value =
        serde_json::from_slice(&std::fs::read(tmp.path().join("out/points.json")).unwrap())
            .unwrap();
    assert_eq!(
        points["detections"].as_array().unwrap().len(),
        2,
        "{}",
        points["detections"]
    );
    assert_eq!(points["detections"][0]["class"], "surface_void");
    let png = std::fs::read(tmp.path().join("out/depth_map_0.png")).unwrap();
    let map = eds_perceive::png_io::read_depth_png(&png).unwrap();
    assert_eq!((map.width, map.height), (640, 480));
    assert!(map.valid_count() > 10_000, "{}", map.valid_count());
    assert!(tmp.path().join("out/height_map.png").exists());
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        stdout.contains("DETECTED surface_void 0.90 on view 0"),
        "{stdout}"
    );

    // The seed's points.json shape on request.
    let seed = format!(
        "{}points_format = \"seed\"\n",
        seed_config(&house(), &scan, &inference, &camera)
    );
    let out = run(tmp.path(), &seed);
    assert_eq!(out.status.code(), Some(0), "{}", text(&out));
    let points: Value =
        serde_json::from_slice(&std::fs::read(tmp.path().join("out/points.json")).unwrap())
            .unwrap();
    let first = &points["scan_points"][0];
    assert!(
        first["x"].is_number() && first["deviation_mm"].is_number(),
        "{first}"
    );
    assert!(
        points["detections"][0]["z"].is_number(),
        "{}",
        points["detections"]
    );
}

#[test]
fn endpoint_failures_are_exit_2_naming_the_endpoint_and_nothing_is_written() {
    let tmp = tempfile::tempdir().unwrap();
    let (scan, station, centre) = small_scan(tmp.path());
    let camera = format!("views = [{{ position = {station:?}, look_at = {centre:?} }}]\n");
    let dead = format!("http://127.0.0.1:{}/detect", eds_tests::ingest::dead_port());
    let (failing, _) = server((500, "{\"error\": \"model not loaded\"}"));
    let (malformed, _) = server((200, "[{\"x\": 1, \"y\": "));
    let (outside, _) = server((200, "[{\"x\": 900, \"y\": 10, \"w\": 20, \"h\": 20}]"));
    for (url, why) in [
        (&dead, "connect"),
        (&failing, "500"),
        (&malformed, "JSON"),
        (&outside, "x"),
    ] {
        let inference = format!("mode = \"http\"\nendpoint = {url:?}\nretries = 1");
        let _ = std::fs::remove_dir_all(tmp.path().join("out"));
        let out = run(
            tmp.path(),
            &seed_config(&house(), &scan, &inference, &camera),
        );
        let t = text(&out);
        assert_eq!(out.status.code(), Some(2), "{url}: {t}");
        assert!(t.contains(url.as_str()), "names the endpoint: {t}");
        assert!(t.to_lowercase().contains(&why.to_lowercase()), "{why}: {t}");
        assert!(!tmp.path().join("out/report.json").exists(), "{t}");
    }
    // --json says inference_failed.
    let inference = format!("mode = \"http\"\nendpoint = {dead:?}\nretries = 0");
    let path = tmp.path().join("config.toml");
    std::fs::write(&path, seed_config(&house(), &scan, &inference, &camera)).unwrap();
    let out = eds(&[
        "inspect",
        "scan",
        "-c",
        &path.display().to_string(),
        "--json",
    ]);
    assert_eq!(out.status.code(), Some(2));
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["code"], "inference_failed", "{v}");
}

#[test]
fn bad_perception_settings_are_refused_naming_the_key() {
    let tmp = tempfile::tempdir().unwrap();
    let scan = tmp.path().join("never-read.ply");
    std::fs::write(
        tmp.path().join("bad-poses.jsonl"),
        "{\"t\": 1.0, \"position\": [0, 0, 0], \"rotation_xyzw\": [0, 0, 0, 1]}\nnot json\n",
    )
    .unwrap();
    let cases: Vec<(&str, &str, &str)> = vec![
        ("mode = \"magic\"", "", "mode = \"magic\""),
        ("mode = \"http\"", "", "needs `endpoint`"),
        (
            "mode = \"http\"\nendpoint = \"http://a/\"\nbase_url = \"http://b/\"",
            "",
            "give the endpoint once",
        ),
        ("mode = \"http\"\nendpoint = \"ftp://a/\"", "", "ftp://a/"),
        (
            "mode = \"http\"\nendpoint = \"http://a/\"\nconfidence = 2",
            "",
            "confidence = 2",
        ),
        (
            "mode = \"http\"\nendpoint = \"http://a/\"\nbatch = 1",
            "",
            "unknown field `batch`",
        ),
        (
            "mode = \"http\"\nendpoint = \"http://a/\"",
            "views = [{ time_s = 1.0 }]",
            "needs [camera] poses_path",
        ),
        (
            "mode = \"http\"\nendpoint = \"http://a/\"",
            "views = [{ position = [1, 1, 1], look_at = [1, 1, 1] }]",
            "views[0]",
        ),
        (
            "mode = \"http\"\nendpoint = \"http://a/\"",
            "views = [{ position = [1, 1, 1] }]",
            "views[0]",
        ),
        (
            "mode = \"http\"\nendpoint = \"http://a/\"",
            "views = [{ time_s = 1.0 }]\nposes_path = \"bad-poses.jsonl\"",
            "bad-poses.jsonl:2",
        ),
        (
            "mode = \"builtin\"\nmodel_path = \"no-such-model.onnx\"",
            "",
            "no-such-model.onnx",
        ),
    ];
    for (inference, camera, want) in cases {
        let out = run(tmp.path(), &seed_config(&house(), &scan, inference, camera));
        let t = text(&out);
        assert_eq!(out.status.code(), Some(2), "{inference} / {camera}: {t}");
        assert!(
            t.contains(want),
            "{inference} / {camera}: want {want:?} in {t}"
        );
        assert!(t.contains("config.toml"), "names the file: {t}");
    }
    // The intrinsics are checked.
    let bad = seed_config(
        &house(),
        &scan,
        "mode = \"http\"\nendpoint = \"http://a/\"",
        "",
    )
    .replace("fx = 525.0", "fx = -1.0");
    let out = run(tmp.path(), &bad);
    assert_eq!(out.status.code(), Some(2), "{}", text(&out));
    assert!(text(&out).contains("[camera]"), "{}", text(&out));
}

#[test]
fn the_builtin_model_runs_through_onnx_runtime_end_to_end() {
    let tmp = tempfile::tempdir().unwrap();
    let (scan, station, centre) = small_scan(tmp.path());
    let model = eds_tests::ingest::workspace_root().join("models/detect.onnx");
    let camera = format!("views = [{{ position = {station:?}, look_at = {centre:?} }}]\n");
    let inference = format!(
        "mode = \"builtin\"\nmodel_path = {:?}",
        model.display().to_string()
    );
    let out = run(
        tmp.path(),
        &seed_config(&house(), &scan, &inference, &camera),
    );
    assert!(out.status.code().is_some_and(|c| c <= 1), "{}", text(&out));
    let r = report(tmp.path());
    assert_eq!(r["perception"]["backend"], "builtin", "{}", r["perception"]);
    // 0.25° steps from 6 m land points ≈ 2 px apart: sparser than the model's training maps,
    // and the report says so instead of silently finding nothing.
    assert!(
        r["perception"]["views"][0]["fill"].as_f64().unwrap() < 0.5,
        "{}",
        r["perception"]["views"][0]
    );
    assert!(
        r["warnings"].to_string().contains("sparse_view"),
        "{}",
        r["warnings"]
    );
    assert!(
        r["perception"]["views"][0]["valid_pixels"]
            .as_u64()
            .unwrap()
            > 10_000
    );
    // Whatever the (synthetic-data) model finds is well formed: a known class, a confidence
    // at or over the threshold, a box inside the image, located from depths or unlocated.
    for d in r["detections"].as_array().unwrap() {
        let class = d["class"].as_str().unwrap();
        assert!(eds_perceive::infer::CLASSES.contains(&class), "{d}");
        assert!(d["confidence"].as_f64().unwrap() >= 0.5, "{d}");
        let b: Vec<f64> = serde_json::from_value(d["pixel_box"].clone()).unwrap();
        assert!(
            b[0] >= 0.0 && b[1] >= 0.0 && b[2] > 0.0 && b[3] > 0.0,
            "{d}"
        );
        let kind = d["location"]["kind"].as_str().unwrap();
        assert_eq!(d["position"].is_null(), kind != "located", "{d}");
    }
    // A library that is not there is an error naming where it was looked for, not a crash.
    let path = tmp.path().join("config.toml");
    let out = std::process::Command::new(bin("eds"))
        .args(["inspect", "scan", "-c", &path.display().to_string()])
        .env("ORT_DYLIB_PATH", "/nonexistent/libonnxruntime.so")
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2), "{}", text(&out));
    assert!(text(&out).contains("ORT_DYLIB_PATH"), "{}", text(&out));
}

#[test]
fn a_scan_without_any_view_still_has_its_height_map_searched() {
    // A real cloud with no scanner position and no [camera] views: no depth map can be
    // projected, but the floor's height map is still sent to the detector, with a warning.
    let tmp = tempfile::tempdir().unwrap();
    let cloud = shared_data().join("pointclouds/fragment.pcd");
    let (url, served) = server((200, "[]"));
    let config = format!(
        "scan_path = {c:?}\n[reference]\nmode = \"baseline\"\nbaseline_path = {c:?}\n[inference]\nmode = \"http\"\nendpoint = {url:?}\n[output]\ndir = \"out\"\n",
        c = cloud.display().to_string()
    );
    let out = run(tmp.path(), &config);
    assert_eq!(out.status.code(), Some(0), "{}", text(&out));
    assert_eq!(
        served.load(Ordering::SeqCst),
        1,
        "the height map is searched once"
    );
    let r = report(tmp.path());
    assert!(
        r["warnings"].to_string().contains("no_views"),
        "{}",
        r["warnings"]
    );
    assert_eq!(r["perception"]["views"], serde_json::json!([]));
    assert!(
        r["perception"]["height_map"]["floor_points"]
            .as_u64()
            .unwrap()
            > 0
    );
    assert!(tmp.path().join("out/height_map.png").exists());
}

/// The CI scenario of models/MODEL_CARD.md: the ground floor of AC20-FZK-Haus scanned from one
/// station, with a surface void, a misaligned panel and a group of exposed rebar on the wall in
/// front of it (models/scenario/defects.toml). Through `eds inspect scan` with the built-in
/// model, the most confident detection of each class is the injected defect of that class,
/// located in 3D at its place and on its element.
#[test]
fn the_builtin_model_finds_classifies_and_locates_the_injected_defects() {
    let tmp = tempfile::tempdir().unwrap();
    let root = eds_tests::ingest::workspace_root();
    let ifc = shared_data().join("ifc/AC20-FZK-Haus.ifc");
    let (scan, truth) = (tmp.path().join("scan.ply"), tmp.path().join("truth.json"));
    let out = eds(&[
        "inspect",
        "simulate",
        "--ifc",
        &ifc.display().to_string(),
        "--storey",
        "Erdgeschoss",
        "--station=6.0,8.333,1.5",
        "--step-deg",
        "0.1",
        "--seed",
        "1",
        "--defects",
        &root
            .join("models/scenario/defects.toml")
            .display()
            .to_string(),
        "--truth",
        &truth.display().to_string(),
        "--out",
        &scan.display().to_string(),
    ]);
    assert!(out.status.success(), "{}", text(&out));
    let camera = "views = [{ position = [6.0, 8.333, 1.5], look_at = [6.0, 6.0, 1.4] }]\n";
    let inference = format!(
        "mode = \"builtin\"\nmodel_path = {:?}",
        root.join("models/detect.onnx").display().to_string()
    );
    let out = run(tmp.path(), &seed_config(&ifc, &scan, &inference, camera));
    assert!(out.status.code().is_some_and(|c| c <= 1), "{}", text(&out));
    let r = report(tmp.path());
    assert!(
        !r["warnings"].to_string().contains("sparse_view"),
        "{}",
        r["warnings"]
    );
    let found = r["detections"].as_array().unwrap();
    let truth: Value = serde_json::from_slice(&std::fs::read(&truth).unwrap()).unwrap();
    let class_of = |kind: &str| match kind {
        "depression" => "surface_void",
        "panel" => "misalignment",
        "rebar" => "rebar_exposure",
        other => panic!("unexpected defect kind {other}"),
    };
    let at = |v: &Value| -> [f64; 3] { serde_json::from_value(v.clone()).unwrap() };
    let dist = |a: [f64; 3], b: [f64; 3]| {
        ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
    };
    let defects = truth["defects"].as_array().unwrap();
    assert_eq!(defects.len(), 3, "{truth}");
    for t in defects {
        let class = class_of(t["kind"].as_str().unwrap());
        let centroid = at(&t["centroid"]);
        // Within half the defect's extent (at least 0.1 m) of its centroid.
        let outline: Vec<[f64; 3]> = serde_json::from_value(t["outline"].clone()).unwrap();
        let extent = outline
            .iter()
            .map(|p| dist(*p, centroid))
            .fold(0.0, f64::max);
        let tolerance = (0.5 * extent).max(0.1);
        // The most confident detection of the class is the injected defect (the model's
        // smaller false detections near it are allowed; see the model card).
        let best = found
            .iter()
            .filter(|d| d["class"] == class && !d["position"].is_null())
            .max_by(|a, b| {
                let c = |d: &Value| d["confidence"].as_f64().unwrap();
                c(a).total_cmp(&c(b))
            });
        let Some(best) = best else {
            panic!(
                "no located {class}; detections: {}",
                serde_json::to_string_pretty(found).unwrap()
            )
        };
        let d = dist(at(&best["position"]), centroid);
        assert!(
            d <= tolerance,
            "the most confident {class} is {d:.2} m from the defect at {centroid:?} (tolerance {tolerance:.2} m): {best}"
        );
        assert_eq!(best["element"], t["element"], "{best}");
        assert_eq!(best["location"]["kind"], "located", "{best}");
        assert_eq!(best["map"], "depth", "{best}");
    }
}
