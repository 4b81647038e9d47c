use super::super::{fit_control_points, ControlPair, Transform};
use super::Rng;
use crate::geom::{norm, sub, V3};
use proptest::prelude::*;

fn pairs_under(t: &Transform, scan: &[V3]) -> Vec<ControlPair> {
    scan.iter()
        .enumerate()
        .map(|(i, &s)| ControlPair {
            name: format!("M{}", i + 1),
            scan: s,
            design: t.apply(s),
        })
        .collect()
}

/// Largest entry-wise difference of two transforms (rotation, translation / 1 m, scale).
fn transform_gap(a: &Transform, b: &Transform) -> f64 {
    let mut g = (a.scale - b.scale).abs();
    for i in 0..3 {
        g = g.max((a.translation[i] - b.translation[i]).abs());
        for j in 0..3 {
            g = g.max((a.rotation[i][j] - b.rotation[i][j]).abs());
        }
    }
    g
}

fn det(r: &[[f64; 3]; 3]) -> f64 {
    r[0][0] * (r[1][1] * r[2][2] - r[1][2] * r[2][1])
        - r[0][1] * (r[1][0] * r[2][2] - r[1][2] * r[2][0])
        + r[0][2] * (r[1][0] * r[2][1] - r[1][1] * r[2][0])
}

#[test]
fn three_coplanar_markers_recover_a_rigid_transform_exactly() {
    // Three points: the cross-covariance has rank 2, so its SVD alone may give a reflection.
    let t = Transform::from_axis_angle([0.2, -0.5, 1.0], 37f64.to_radians(), [512.25, -88.5, 3.0]);
    let pairs = pairs_under(&t, &[[0.0, 0.0, 0.0], [4.0, 0.0, 0.0], [0.0, 3.0, 0.0]]);
    let fit = fit_control_points(&pairs, false).unwrap();
    assert!(
        transform_gap(&fit.transform, &t) < 1e-12,
        "{:?}",
        fit.transform
    );
    assert!((det(&fit.transform.rotation) - 1.0).abs() < 1e-12);
    assert!(fit.rms_m < 1e-12 && fit.max_m < 1e-12);
    assert_eq!(fit.residuals_m.len(), 3);
}

#[test]
fn umeyama_recovers_scale() {
    let t = Transform {
        scale: 0.001, // scan in millimetres, design in metres
        ..Transform::from_axis_angle([0.0, 0.0, 1.0], 0.5, [10.0, 20.0, 0.0])
    };
    let pairs = pairs_under(
        &t,
        &[
            [0.0, 0.0, 0.0],
            [4000.0, 0.0, 0.0],
            [0.0, 3000.0, 0.0],
            [0.0, 0.0, 2500.0],
        ],
    );
    let fit = fit_control_points(&pairs, true).unwrap();
    assert!(
        transform_gap(&fit.transform, &t) < 1e-12,
        "{:?}",
        fit.transform
    );
    // The rigid fit cannot absorb the scale and says so in its residuals.
    let rigid = fit_control_points(&pairs, false).unwrap();
    assert_eq!(rigid.transform.scale, 1.0);
    assert!(rigid.rms_m > 100.0);
}

#[test]
fn mirrored_design_gives_a_proper_rotation_not_a_reflection() {
    // The design is the scan mirrored in the plane x = 0: no rotation maps one onto the other.
    let scan = [
        [1.0, 0.0, 0.0],
        [0.0, 1.0, 0.0],
        [0.0, 0.0, 1.0],
        [2.0, 2.0, 2.0],
    ];
    let pairs: Vec<ControlPair> = scan
        .iter()
        .enumerate()
        .map(|(i, s)| ControlPair {
            name: format!("M{i}"),
            scan: *s,
            design: [-s[0], s[1], s[2]],
        })
        .collect();
    for with_scale in [false, true] {
        let fit = fit_control_points(&pairs, with_scale).unwrap();
        assert!((det(&fit.transform.rotation) - 1.0).abs() < 1e-12);
        assert!(fit.transform.scale > 0.0);
        // The best proper rotation leaves a residual that the reflection would not.
        assert!(fit.rms_m > 0.1, "rms {}", fit.rms_m);
    }
}

#[test]
fn noisy_markers_give_the_expected_residuals() {
    // n markers with isotropic noise σ per axis: E[Σ r²] = σ² (3n − 6) for a rigid fit
    // (3n observations, 6 parameters absorb part of the noise).
    let mut rng = Rng::new(11);
    let sigma = 0.002;
    let n = 40;
    let t = Transform::from_axis_angle([1.0, 1.0, 0.3], 1.2, [100.0, -50.0, 7.0]);
    let (mut sum_sq, trials) = (0.0, 200);
    for _ in 0..trials {
        let scan: Vec<V3> = (0..n).map(|_| rng.v3(-20.0, 20.0)).collect();
        let mut pairs = pairs_under(&t, &scan);
        for p in &mut pairs {
            for k in 0..3 {
                p.design[k] += sigma * rng.gauss();
            }
        }
        let fit = fit_control_points(&pairs, false).unwrap();
        assert!(fit.transform.max_displacement_m(&t, &scan) < 0.005);
        sum_sq += fit.residuals_m.iter().map(|r| r * r).sum::<f64>();
        // Residuals are the distances after the fit, in input order.
        for (p, r) in pairs.iter().zip(&fit.residuals_m) {
            assert!((norm(sub(fit.transform.apply(p.scan), p.design)) - r).abs() < 1e-15);
        }
    }
    let expected = sigma * sigma * (3.0 * n as f64 - 6.0);
    let mean = sum_sq / trials as f64;
    assert!(
        (mean / expected - 1.0).abs() < 0.05,
        "mean Σr² {mean:e}, expected {expected:e}"
    );
}

#[test]
fn worst_marker_is_the_one_moved() {
    let t = Transform::identity();
    let mut pairs = pairs_under(
        &t,
        &[
            [0.0, 0.0, 0.0],
            [10.0, 0.0, 0.0],
            [0.0, 10.0, 0.0],
            [0.0, 0.0, 10.0],
            [10.0, 10.0, 10.0],
        ],
    );
    pairs[2].design[2] += 0.01;
    let fit = fit_control_points(&pairs, false).unwrap();
    assert_eq!(fit.worst().unwrap().0, 2);
    assert_eq!(fit.max_m, fit.worst().unwrap().1);
}

#[test]
fn collinear_markers_are_refused() {
    let t = Transform::from_axis_angle([0.0, 0.0, 1.0], 0.3, [1.0, 2.0, 3.0]);
    let pairs = pairs_under(
        &t,
        &[
            [0.0, 0.0, 0.0],
            [1.0, 1.0, 1.0],
            [2.0, 2.0, 2.0],
            [5.0, 5.0, 5.0],
        ],
    );
    let e = fit_control_points(&pairs, false).unwrap_err();
    assert_eq!(e.code, "degenerate_control_points");
    assert!(
        e.message
            .starts_with("the scan control points are collinear"),
        "{}",
        e.message
    );
    // Nearly collinear: 1 µm off a 5 m line is still refused.
    let mut p = pairs.clone();
    p[1].scan[0] += 1e-6;
    assert_eq!(
        fit_control_points(&p, true).unwrap_err().code,
        "degenerate_control_points"
    );
}

#[test]
fn coincident_markers_are_refused() {
    let pairs = pairs_under(&Transform::identity(), &[[1.0, 2.0, 3.0]; 4]);
    let e = fit_control_points(&pairs, true).unwrap_err();
    assert_eq!(e.code, "degenerate_control_points");
    assert!(e.message.contains("all coincide"), "{}", e.message);
}

#[test]
fn collinear_design_side_is_refused() {
    let mut pairs = pairs_under(
        &Transform::identity(),
        &[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]],
    );
    pairs[2].design = [2.0, 0.0, 0.0];
    let e = fit_control_points(&pairs, false).unwrap_err();
    assert!(
        e.message
            .starts_with("the design control points are collinear"),
        "{}",
        e.message
    );
}

#[test]
fn too_few_and_non_finite_are_refused_at_fit_time() {
    let pairs = pairs_under(&Transform::identity(), &[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]);
    let e = fit_control_points(&pairs, false).unwrap_err();
    assert_eq!(e.code, "too_few_control_points");
    assert_eq!(
        e.message,
        "control-point fit: 2 control point pairs given, at least 3 are needed"
    );
    let mut pairs = pairs_under(
        &Transform::identity(),
        &[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]],
    );
    pairs[1].design[1] = f64::NAN;
    let e = fit_control_points(&pairs, false).unwrap_err();
    assert_eq!(e.code, "non_finite");
    assert!(e.message.contains("M2"));
}

fn similarity() -> impl Strategy<Value = Transform> {
    (
        proptest::array::uniform3(-1.0f64..1.0),
        -3.1f64..3.1,
        proptest::array::uniform3(-1000.0f64..1000.0),
        0.2f64..5.0,
    )
        .prop_filter("axis", |(a, ..)| norm(*a) > 1e-3)
        .prop_map(|(axis, angle, t, s)| Transform {
            scale: s,
            ..Transform::from_axis_angle(axis, angle, t)
        })
}

proptest! {
    #[test]
    fn random_similarity_is_recovered(
        t in similarity(),
        scan in proptest::collection::vec(proptest::array::uniform3(-50.0f64..50.0), 4..12),
    ) {
        let pairs = pairs_under(&t, &scan);
        prop_assume!(fit_control_points(&pairs, true).is_ok()); // random sets are rarely degenerate
        let fit = fit_control_points(&pairs, true).unwrap();
        prop_assert!(transform_gap(&fit.transform, &t) < 1e-9, "{:?} vs {:?}", fit.transform, t);
        prop_assert!(fit.rms_m < 1e-9);
        // Rigid: the same with scale 1.
        let rigid = Transform { scale: 1.0, ..t };
        let fit = fit_control_points(&pairs_under(&rigid, &scan), false).unwrap();
        prop_assert!(transform_gap(&fit.transform, &rigid) < 1e-9);
    }
}
