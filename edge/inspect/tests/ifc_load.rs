//! The IFC loader on the shared real files: known element counts, storeys, units, mesh
//! sanity (finite, closed where the solid is closed, outward), the model filter, and bad
//! input read from disk.

use eds_inspect::ifc::{self, IfcErrorKind, LoadReport};
use eds_inspect::model::{Filter, Model};
use std::collections::BTreeMap;
use std::path::PathBuf;

fn shared_ifc(name: &str) -> PathBuf {
    let dir = match std::env::var_os("EDS_SHARED_DATA") {
        Some(d) => PathBuf::from(d),
        None => PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data"),
    };
    dir.join("ifc").join(name)
}

fn load(name: &str) -> (Model, LoadReport) {
    ifc::load_with_report(&shared_ifc(name)).unwrap_or_else(|e| panic!("{e}"))
}

fn count(model: &Model, class: &str) -> usize {
    let mut m = model.clone();
    m.retain(&Filter {
        classes: vec![class.to_string()],
        ..Filter::default()
    });
    m.elements.len()
}

fn classes(model: &Model) -> BTreeMap<&str, usize> {
    let mut out = BTreeMap::new();
    for e in &model.elements {
        *out.entry(e.class.as_str()).or_default() += 1;
    }
    out
}

/// Every vertex finite, every triangle non-degenerate, indices in range.
fn assert_sane(model: &Model) {
    for e in &model.elements {
        assert!(
            !e.mesh.triangles.is_empty(),
            "{} has no triangles",
            e.global_id
        );
        for v in &e.mesh.vertices {
            assert!(v.iter().all(|c| c.is_finite()), "{}: {v:?}", e.global_id);
        }
        for (t, tri) in e.mesh.triangles.iter().enumerate() {
            assert!(tri.iter().all(|&i| (i as usize) < e.mesh.vertices.len()));
            assert!(
                e.mesh.triangle_area(t) > 0.0,
                "{} triangle {t}",
                e.global_id
            );
        }
        assert_eq!(e.global_id.len(), 22, "GlobalId {:?}", e.global_id);
    }
}

/// Closed meshes wind outward (positive volume), the report lists exactly the open ones, and
/// only the GlobalIds in `may_be_open` are open (`None`: any may be). Returns the problems.
fn closed_outward_problems(
    model: &Model,
    report: &LoadReport,
    may_be_open: Option<&[&str]>,
) -> Vec<String> {
    let mut problems = Vec::new();
    for e in &model.elements {
        let closed = ifc::is_closed(&e.mesh);
        if report.open_meshes.contains(&e.express_id) == closed {
            problems.push(format!("report wrong about #{}", e.express_id));
        }
        if closed {
            let v = ifc::signed_volume(&e.mesh);
            if v <= 0.0 {
                problems.push(format!("{} {} volume {v}", e.class, e.global_id));
            }
        } else if may_be_open.is_some_and(|ok| !ok.contains(&e.global_id.as_str())) {
            problems.push(format!(
                "{} {} '{}' (#{}) is not closed",
                e.class, e.global_id, e.name, e.express_id
            ));
        }
    }
    problems
}

#[test]
fn fzk_haus_counts_storeys_and_filter() {
    let (model, report) = load("AC20-FZK-Haus.ifc");
    println!("{:?}", classes(&model));
    assert!(report.skipped.is_empty(), "{:?}", report.skipped);
    assert_eq!(model.schema, "IFC4");
    assert_eq!(model.length_unit_m, 1.0);
    assert_eq!(model.file_blake3.len(), 64);
    assert_eq!(count(&model, "IfcWall"), 13);
    assert_eq!(count(&model, "IfcWallStandardCase"), 13);
    assert_eq!(count(&model, "IfcSlab"), 4);
    assert_eq!(count(&model, "IfcWindow"), 11);
    assert_eq!(count(&model, "IfcDoor"), 5);
    assert_eq!(model.elements.len(), 82);
    assert_sane(&model);

    let mut storeys: BTreeMap<Option<&str>, usize> = BTreeMap::new();
    for e in &model.elements {
        *storeys.entry(e.storey.as_deref()).or_default() += 1;
    }
    println!("storeys {storeys:?}");
    assert_eq!(
        storeys.keys().copied().collect::<Vec<_>>(),
        vec![Some("Dachgeschoss"), Some("Erdgeschoss")],
        "every element is on one of the two storeys"
    );
    let mut ground = model.clone();
    ground.retain(&Filter {
        storeys: vec!["Erdgeschoss".into()],
        classes: vec!["ifcwall".into()],
        ..Filter::default()
    });
    assert!(!ground.elements.is_empty());
    assert!(ground
        .elements
        .iter()
        .all(|e| e.storey.as_deref() == Some("Erdgeschoss") && e.class == "IfcWallStandardCase"));
    let first = &model.elements[0];
    let mut one = model.clone();
    one.retain(&Filter {
        global_ids: vec![first.global_id.clone()],
        ..Filter::default()
    });
    assert_eq!(one.elements.len(), 1);
    assert_eq!(model.by_global_id(&first.global_id).unwrap().0, 0);
    // The house is about 12 × 10 m on plan and 7 m high in metres.
    let b = model.bbox();
    let size = [0, 1, 2].map(|k| b.max[k] - b.min[k]);
    println!("bbox {b:?} size {size:?}");
    assert!(size.iter().all(|&s| (4.0..40.0).contains(&s)), "{size:?}");
}

#[test]
fn duplex_counts() {
    let (model, report) = load("duplex.ifc");
    println!("{:?}", classes(&model));
    assert!(report.skipped.is_empty(), "{:?}", report.skipped);
    assert_eq!(model.schema, "IFC2X3");
    assert_eq!(count(&model, "IfcWall"), 57);
    assert_eq!(count(&model, "IfcSlab"), 21);
    assert_sane(&model);
    assert!(model.elements.iter().all(|e| e.storey.is_some()));
}

#[test]
fn example_counts() {
    let (model, report) = load("example.ifc");
    println!("{:?}", classes(&model));
    assert!(report.skipped.is_empty(), "{:?}", report.skipped);
    assert_eq!(count(&model, "IfcColumn"), 42);
    assert_eq!(count(&model, "IfcBeam"), 43);
    assert_sane(&model);
}

#[test]
fn open_house_millimetres_come_out_in_metres() {
    let (model, report) = load("IfcOpenHouse_IFC4.ifc");
    assert!(report.skipped.is_empty(), "{:?}", report.skipped);
    assert_eq!(model.length_unit_m, 0.001);
    assert_sane(&model);
    let b = model.bbox();
    let size = [0, 1, 2].map(|k| b.max[k] - b.min[k]);
    println!("bbox {b:?} size {size:?}");
    assert!(size.iter().all(|&s| (2.0..30.0).contains(&s)), "{size:?}");
}

#[test]
fn meshes_are_closed_and_outward_where_the_solid_is() {
    // The two FZK railings are closed tubes meshed with T-junctions at the caps (see
    // tests/ifc_oracle.rs); duplex has Revit surface models that are open in the source too
    // (IfcOpenShell's meshes are open there as well; the oracle test compares element by element).
    let fzk_railings = ["0o5vgCKyTBzO5$QJcI2YDP", "09axaKU7X1_O8n6dmmiZ1E"];
    let mut problems = Vec::new();
    for (file, may_be_open) in [
        ("AC20-FZK-Haus.ifc", Some(&fzk_railings[..])),
        ("example.ifc", Some(&[][..])),
        ("IfcOpenHouse_IFC4.ifc", Some(&[][..])),
        ("duplex.ifc", None),
    ] {
        let (model, report) = load(file);
        println!(
            "{file}: {} elements, {} open, {} degenerate dropped, {} shells flipped",
            model.elements.len(),
            report.open_meshes.len(),
            report.degenerate_triangles_dropped,
            report.shells_flipped
        );
        problems.extend(closed_outward_problems(&model, &report, may_be_open));
    }
    assert!(problems.is_empty(), "{}", problems.join("\n"));
}

#[test]
fn bad_files_on_disk() {
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("nope.ifc");
    let e = ifc::load(&missing).unwrap_err();
    assert_eq!(e.kind, IfcErrorKind::Io);
    assert!(e.file.ends_with("nope.ifc"), "{e}");

    let real = std::fs::read(shared_ifc("IfcOpenHouse_IFC4.ifc")).unwrap();
    let cut = dir.path().join("cut.ifc");
    std::fs::write(&cut, &real[..real.len() / 2]).unwrap();
    let e = ifc::load(&cut).unwrap_err();
    assert_eq!(e.kind, IfcErrorKind::Truncated, "{e}");
    assert!(
        e.to_string().contains("cut.ifc") && e.message.contains("line"),
        "{e}"
    );

    let png = dir.path().join("image.ifc");
    std::fs::write(&png, b"\x89PNG\r\n\x1a\n....").unwrap();
    assert_eq!(ifc::load(&png).unwrap_err().kind, IfcErrorKind::NotStep);
}

/// Prints the best of three load times per shared file (no assertion: run with `--release
/// -- --nocapture load_times` for the numbers in docs/ifc.md).
#[test]
fn load_times() {
    let mut files: Vec<PathBuf> = Vec::new();
    for dir in [shared_ifc(""), shared_ifc("geometry-cases")] {
        let mut v: Vec<PathBuf> = std::fs::read_dir(&dir)
            .unwrap()
            .map(|e| e.unwrap().path())
            .filter(|p| p.extension().is_some_and(|x| x == "ifc"))
            .collect();
        v.sort();
        files.extend(v);
    }
    println!(
        "{:<34} {:>9} {:>9} {:>10} {:>9}",
        "file", "bytes", "elements", "triangles", "best ms"
    );
    for f in files {
        let bytes = std::fs::read(&f).unwrap();
        let mut best = f64::INFINITY;
        let mut model = None;
        for _ in 0..3 {
            let t = std::time::Instant::now();
            model = Some(ifc::load_bytes(&bytes, &f.display().to_string()).unwrap());
            best = best.min(t.elapsed().as_secs_f64() * 1e3);
        }
        let m = model.unwrap();
        println!(
            "{:<34} {:>9} {:>9} {:>10} {:>9.1}",
            f.file_name().unwrap().to_string_lossy(),
            bytes.len(),
            m.elements.len(),
            m.triangle_count(),
            best
        );
    }
}
