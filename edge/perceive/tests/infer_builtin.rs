//! The built-in backend end to end with the real ONNX Runtime and the test model
//! `fixtures/threshold.onnx` (tools/perceive/make_test_model.py: stride 8, a patch raised
//! by more than 2 cm is `rebar_exposure`, one depressed by more than 2 cm `surface_void`).
//!
//! The library is found as the product finds it (`ORT_DYLIB_PATH`, else the `onnxruntime`
//! wheel in the usual site-packages; CI installs it with infra/python-tools.sh): when it is
//! absent these tests fail with the lookup's message, they are not skipped.

use std::path::PathBuf;
use std::time::Instant;

use eds_perceive::depth::DepthMap;
use eds_perceive::height::HeightMap;
use eds_perceive::infer::builtin::BuiltinBackend;
use eds_perceive::infer::{
    backend, BackendConfig, Detection, InferenceBackend, InferenceError, InferenceMode, MapInput,
    MapKind,
};

fn fixture() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/threshold.onnx")
}

fn config(model: PathBuf) -> BackendConfig {
    BackendConfig {
        mode: InferenceMode::Builtin,
        model_path: model,
        ..BackendConfig::default()
    }
}

fn open() -> BuiltinBackend {
    BuiltinBackend::new(&config(fixture())).unwrap_or_else(|e| panic!("{e}"))
}

/// A 100×70 view of a wall 2 m away with: a raised patch (1.95 m) on pixels x 16..40,
/// y 8..24; a depressed one (2.05 m) on x 64..88, y 40..56; a raised one crossing the
/// right and bottom edges (x 80..100, y 56..70: cut by the padding); a raised single cell
/// (x 40..48, y 48..56: dropped, < 4 cells); a hole (no data) on x 0..16, y 40..70.
fn wall() -> DepthMap {
    let (w, h) = (100u32, 70u32);
    let mut depth = vec![2.0f32; (w * h) as usize];
    for v in 0..h {
        for u in 0..w {
            let d = &mut depth[(v * w + u) as usize];
            let raised = ((16..40).contains(&u) && (8..24).contains(&v))
                || ((80..100).contains(&u) && (56..70).contains(&v))
                || ((40..48).contains(&u) && (48..56).contains(&v));
            if raised {
                *d = 1.95;
            } else if (64..88).contains(&u) && (40..56).contains(&v) {
                *d = 2.05;
            } else if u < 16 && v >= 40 {
                *d = f32::NAN;
            }
        }
    }
    DepthMap {
        width: w,
        height: h,
        depth,
    }
}

/// A 40×24 floor at 0 with a 5 cm bump on cells x 8..24, y 8..24 and empty cells
/// on x 32..40.
fn floor() -> HeightMap {
    let (w, h) = (40u32, 24u32);
    let mut max_z = vec![0.0f32; (w * h) as usize];
    for v in 0..h {
        for u in 0..w {
            let z = &mut max_z[(v * w + u) as usize];
            if (8..24).contains(&u) && (8..24).contains(&v) {
                *z = 0.05;
            } else if u >= 32 {
                *z = f32::NAN;
            }
        }
    }
    HeightMap {
        origin_x: 0.0,
        origin_y: 0.0,
        cell_m: 0.01,
        width: w,
        height: h,
        base_z: 0.0,
        min_z: max_z.clone(),
        max_z,
    }
}

fn flat_floor() -> HeightMap {
    HeightMap {
        max_z: vec![0.0; 16 * 16],
        min_z: vec![0.0; 16 * 16],
        width: 16,
        height: 16,
        ..floor()
    }
}

fn boxes(dets: &[Detection], map: MapKind) -> Vec<(String, [f64; 4])> {
    dets.iter()
        .filter(|d| d.map == map)
        .map(|d| (d.class.clone().unwrap(), [d.x, d.y, d.w, d.h]))
        .collect()
}

#[test]
fn finds_the_patches_on_a_depth_map() {
    let b = open();
    assert_eq!(b.name(), "builtin");
    let (depth, height) = (wall(), flat_floor());
    let dets = b
        .detect(&MapInput {
            depth: &depth,
            height: &height,
            detect_height: true,
        })
        .unwrap();
    let got = boxes(&dets, MapKind::Depth);
    assert_eq!(
        got,
        vec![
            ("surface_void".to_string(), [64.0, 40.0, 24.0, 16.0]),
            ("rebar_exposure".to_string(), [16.0, 8.0, 24.0, 16.0]),
            ("rebar_exposure".to_string(), [80.0, 56.0, 20.0, 14.0]),
        ],
        "{dets:?}"
    );
    assert!(boxes(&dets, MapKind::Height).is_empty(), "{dets:?}");
    for d in &dets {
        let c = d.confidence.unwrap();
        assert!(c > 0.99 && c <= 1.0, "{d:?}");
    }
}

#[test]
fn height_map_detections_are_marked() {
    let b = open();
    let depth = DepthMap {
        width: 32,
        height: 16,
        depth: vec![2.0; 32 * 16],
    };
    let height = floor();
    let dets = b
        .detect(&MapInput {
            depth: &depth,
            height: &height,
            detect_height: true,
        })
        .unwrap();
    assert!(boxes(&dets, MapKind::Depth).is_empty(), "{dets:?}");
    assert_eq!(
        boxes(&dets, MapKind::Height),
        vec![("rebar_exposure".to_string(), [8.0, 8.0, 16.0, 16.0])],
        "{dets:?}"
    );
}

#[test]
fn through_the_mode_switch() {
    let b = backend(&config(fixture())).unwrap().unwrap();
    assert_eq!(b.name(), "builtin");
}

#[test]
fn latency_of_the_test_model() {
    let b = open();
    let (depth, height) = (wall(), flat_floor());
    let input = MapInput {
        depth: &depth,
        height: &height,
        detect_height: true,
    };
    b.detect(&input).unwrap();
    let n = 20;
    let t = Instant::now();
    for _ in 0..n {
        b.detect(&input).unwrap();
    }
    let per = t.elapsed() / n;
    eprintln!(
        "threshold.onnx, 100×70 depth + 16×16 height map, 1 intra-op thread: {per:?} per detect ({})",
        b.library_path().display()
    );
}

#[test]
fn missing_model_is_a_clear_error() {
    let path = PathBuf::from("/nonexistent/models/detect.onnx");
    let e = BuiltinBackend::new(&config(path)).unwrap_err();
    assert!(matches!(e, InferenceError::Unavailable(_)), "{e:?}");
    let m = e.to_string();
    eprintln!("{m}");
    assert!(
        m.contains("/nonexistent/models/detect.onnx") && m.contains("not found"),
        "{m}"
    );
}

#[test]
fn corrupt_model_is_a_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("detect.onnx");
    std::fs::write(&path, b"this is not an ONNX model\x00\x01\x02").unwrap();
    let e = BuiltinBackend::new(&config(path.clone())).unwrap_err();
    assert!(matches!(e, InferenceError::Unavailable(_)), "{e:?}");
    let m = e.to_string();
    eprintln!("{m}");
    assert!(
        m.contains(&path.display().to_string()) && m.contains("cannot load the model"),
        "{m}"
    );
}

#[test]
fn model_without_the_contract_names_is_refused() {
    // The test model with its input renamed: loads, but is not the contract.
    let bytes = std::fs::read(fixture()).unwrap();
    let renamed = replace_all(&bytes, b"maps", b"mapz");
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("renamed.onnx");
    std::fs::write(&path, renamed).unwrap();
    let m = BuiltinBackend::new(&config(path)).unwrap_err().to_string();
    assert!(m.contains("\"maps\"") && m.contains("mapz"), "{m}");
}

fn replace_all(hay: &[u8], from: &[u8], to: &[u8]) -> Vec<u8> {
    let mut out = Vec::with_capacity(hay.len());
    let mut i = 0;
    while i < hay.len() {
        if hay[i..].starts_with(from) {
            out.extend_from_slice(to);
            i += from.len();
        } else {
            out.push(hay[i]);
            i += 1;
        }
    }
    out
}
