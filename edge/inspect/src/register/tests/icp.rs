use super::super::{icp_point_to_plane, IcpOptions, IcpResult, Robust, Transform};
use super::scene::{Rect, Scene};
use super::Rng;
use crate::geom::{norm, sub, V3};

/// The true scan → design transform of the tests: 2° about a tilted axis, 3 cm shift.
fn truth() -> Transform {
    let t = [0.018, -0.02, 0.012];
    let s = 0.03 / norm(t);
    Transform::from_axis_angle([0.3, -0.2, 1.0], 2f64.to_radians(), t.map(|x| x * s))
}

/// Design points of `scene`, moved into the scan frame by `truth⁻¹`, with noise σ per axis.
fn scan_of(scene: &Scene, n: usize, sigma: f64, seed: u64) -> Vec<V3> {
    let mut rng = Rng::new(seed);
    let inv = truth().inverse();
    scene
        .sample(n, &mut rng)
        .into_iter()
        .map(|p| {
            let q = inv.apply(p);
            [
                q[0] + sigma * rng.gauss(),
                q[1] + sigma * rng.gauss(),
                q[2] + sigma * rng.gauss(),
            ]
        })
        .collect()
}

fn opts() -> IcpOptions {
    IcpOptions {
        max_iterations: 60,
        max_correspondence_m: 0.3,
        convergence_m: 1e-7,
        ..IcpOptions::default()
    }
}

/// (Rotation error in degrees, translation error in metres, largest point displacement on
/// `pts` in metres) of `got` against the truth.
fn errors(got: &IcpResult, pts: &[V3]) -> (f64, f64, f64) {
    let t = truth();
    let d = got.transform.compose(&t.inverse());
    (
        d.rotation_angle_deg(),
        norm(sub(got.transform.translation, t.translation)),
        got.transform.max_displacement_m(&t, pts),
    )
}

fn room() -> Scene {
    Scene::box_room([-2.0, -1.5, 0.0], [2.0, 1.5, 2.5])
}

#[test]
fn box_room_recovers_two_degrees_and_three_centimetres() {
    let scene = room();
    let pts = scan_of(&scene, 20_000, 0.0, 1);
    let r = icp_point_to_plane(&pts, &scene, &Transform::identity(), &opts()).unwrap();
    let (deg, t_m, d_m) = errors(&r, &pts);
    assert!(
        deg < 0.001 && t_m < 1e-4 && d_m < 1e-4,
        "{deg}° {t_m} m {d_m} m; {r:?}"
    );
    assert!(r.converged && !r.degenerate, "{r:?}");
    assert!(r.rms_after_m < 1e-6 && r.rms_before_m > 0.01, "{r:?}");
    assert_eq!(r.unconstrained_dofs, 0);
    assert!(r.inlier_fraction > 0.85, "{r:?}"); // trimming keeps 90 %
    assert_eq!(r.points_used, pts.len());
    assert!(r.require_well_constrained().is_ok());
}

#[test]
fn room_corner_recovers_the_transform() {
    let scene = Scene::corner(3.0, 2.5);
    let pts = scan_of(&scene, 20_000, 0.0, 2);
    let r = icp_point_to_plane(&pts, &scene, &Transform::identity(), &opts()).unwrap();
    let (deg, t_m, d_m) = errors(&r, &pts);
    assert!(
        deg < 0.001 && t_m < 1e-4 && d_m < 1e-4,
        "{deg}° {t_m} m {d_m} m; {r:?}"
    );
    assert!(r.converged && !r.degenerate);
}

#[test]
fn two_millimetre_noise_recovers_within_half_a_millimetre() {
    let scene = room();
    let pts = scan_of(&scene, 50_000, 0.002, 3);
    for robust in [
        Robust::None,
        Robust::default(),
        Robust::Huber { k_m: 0.004 },
        Robust::Tukey { c_m: 0.01 },
    ] {
        let o = IcpOptions { robust, ..opts() };
        let r = icp_point_to_plane(&pts, &scene, &Transform::identity(), &o).unwrap();
        let (deg, t_m, d_m) = errors(&r, &pts);
        assert!(d_m < 5e-4, "{robust:?}: {deg}° {t_m} m {d_m} m; {r:?}");
        assert!(r.converged, "{robust:?}: {r:?}");
        // Point-to-plane RMS ≈ σ (one axis of the noise) for the untrimmed fit.
        if robust == Robust::None {
            assert!((r.rms_after_m / 0.002 - 1.0).abs() < 0.05, "{r:?}");
        }
    }
}

#[test]
fn trimming_resists_clutter_that_plain_least_squares_does_not() {
    // 15 % of the scan is clutter 5–20 cm in front of the floor (furniture, people).
    let scene = room();
    let mut pts = scan_of(&scene, 20_000, 0.0005, 4);
    let mut rng = Rng::new(5);
    let inv = truth().inverse();
    for _ in 0..3_000 {
        let p = [
            rng.range(-1.5, 0.0),
            rng.range(-1.0, 0.0),
            rng.range(0.05, 0.2),
        ];
        pts.push(inv.apply(p));
    }
    let trim = IcpOptions {
        robust: Robust::Trim { fraction: 0.2 },
        ..opts()
    };
    let r = icp_point_to_plane(&pts, &scene, &Transform::identity(), &trim).unwrap();
    let (.., d_trim) = errors(&r, &pts);
    let plain = IcpOptions {
        robust: Robust::None,
        ..opts()
    };
    let r = icp_point_to_plane(&pts, &scene, &Transform::identity(), &plain).unwrap();
    let (.., d_plain) = errors(&r, &pts);
    assert!(d_trim < 5e-4, "trimmed {d_trim}");
    assert!(d_plain > 4.0 * d_trim, "plain {d_plain} trimmed {d_trim}");
}

#[test]
fn a_single_plane_is_reported_degenerate_not_silently_wrong() {
    let floor = Scene(vec![Rect {
        origin: [-3.0, -3.0, 0.0],
        u: [6.0, 0.0, 0.0],
        v: [0.0, 6.0, 0.0],
    }]);
    let pts = scan_of(&floor, 10_000, 0.0, 6);
    let r = icp_point_to_plane(&pts, &floor, &Transform::identity(), &opts()).unwrap();
    assert!(r.degenerate, "{r:?}");
    assert_eq!(r.unconstrained_dofs, 3); // two shifts in the plane, the turn about its normal
    assert!(r.condition_number > super::super::MAX_CONDITION);
    // What the plane does fix is fitted: every point is back on it.
    assert!(r.rms_after_m < 1e-6, "{r:?}");
    // The free directions kept the initial (identity) values instead of drifting: no
    // in-plane shift or turn was invented.
    let d = r.transform;
    assert!(
        d.translation[0].abs() < 1e-3 && d.translation[1].abs() < 1e-3,
        "{d:?}"
    );
    assert!(d.rotation[0][1].abs() < 1e-3, "{d:?}");
    let e = r.require_well_constrained().unwrap_err();
    assert_eq!(e.code, "degenerate_geometry");
    assert!(
        e.message.contains("leave 3 of 6 degrees of freedom"),
        "{}",
        e.message
    );
}

#[test]
fn two_parallel_walls_leave_a_corridor_free() {
    let walls = Scene(vec![
        Rect {
            origin: [0.0, 0.0, 0.0],
            u: [10.0, 0.0, 0.0],
            v: [0.0, 0.0, 3.0],
        },
        Rect {
            origin: [0.0, 2.0, 0.0],
            u: [10.0, 0.0, 0.0],
            v: [0.0, 0.0, 3.0],
        },
    ]);
    let pts = scan_of(&walls, 10_000, 0.0, 7);
    let r = icp_point_to_plane(&pts, &walls, &Transform::identity(), &opts()).unwrap();
    assert!(r.degenerate);
    // Free: along the corridor, up, and the turn about the walls' normal (it moves points
    // only within the walls). The other turns and the shift across are fixed.
    assert_eq!(r.unconstrained_dofs, 3);
    assert!(r.rms_after_m < 1e-6, "{r:?}");
}

#[test]
fn no_overlap_is_an_error() {
    let scene = room();
    let far: Vec<V3> = (0..100).map(|i| [50.0 + i as f64, 0.0, 0.0]).collect();
    let e = icp_point_to_plane(&far, &scene, &Transform::identity(), &opts()).unwrap_err();
    assert_eq!(e.code, "no_overlap");
    assert_eq!(
        e.message,
        "ICP iteration 0: only 0 of 100 sampled scan points lie within 300.0 mm of the design \
         surface (at least 6 are needed); the initial alignment is off or the scan does not \
         overlap the model"
    );
}

#[test]
fn bad_input_is_refused_with_what_was_wrong() {
    let scene = room();
    let pts = scan_of(&scene, 100, 0.0, 8);
    let id = Transform::identity();
    let code = |pts: &[V3], init: &Transform, o: &IcpOptions| {
        icp_point_to_plane(pts, &scene, init, o).unwrap_err().code
    };
    assert_eq!(code(&[], &id, &opts()), "no_points");
    let mut bad = pts.clone();
    bad[17][1] = f64::NAN;
    let e = icp_point_to_plane(&bad, &scene, &id, &opts()).unwrap_err();
    assert_eq!(
        (e.code, e.message.as_str()),
        (
            "non_finite",
            "ICP: scan point 17 has a non-finite coordinate"
        )
    );
    for o in [
        IcpOptions {
            max_correspondence_m: 0.0,
            ..opts()
        },
        IcpOptions {
            convergence_m: f64::NAN,
            ..opts()
        },
        IcpOptions {
            max_points: 3,
            ..opts()
        },
        IcpOptions {
            robust: Robust::Trim { fraction: 0.95 },
            ..opts()
        },
        IcpOptions {
            robust: Robust::Huber { k_m: -1.0 },
            ..opts()
        },
    ] {
        assert_eq!(code(&pts, &id, &o), "invalid_options", "{o:?}");
    }
    let zero_scale = Transform { scale: 0.0, ..id };
    assert_eq!(code(&pts, &zero_scale, &opts()), "invalid_transform");
}

#[test]
fn subsample_is_strided_and_zero_iterations_only_measures() {
    let scene = room();
    let pts = scan_of(&scene, 10_000, 0.0, 9);
    let o = IcpOptions {
        max_points: 1_000,
        max_iterations: 0,
        ..opts()
    };
    let r = icp_point_to_plane(&pts, &scene, &Transform::identity(), &o).unwrap();
    assert_eq!(r.points_used, 1_000);
    assert_eq!(r.iterations, 0);
    assert!(!r.converged);
    assert_eq!(r.transform, Transform::identity());
    assert_eq!(r.rms_before_m, r.rms_after_m);
}

#[test]
fn starting_at_the_answer_converges_at_once() {
    let scene = room();
    let pts = scan_of(&scene, 5_000, 0.0, 10);
    let r = icp_point_to_plane(&pts, &scene, &truth(), &opts()).unwrap();
    assert!(r.converged && r.iterations <= 2, "{r:?}");
    assert!(r.rms_before_m < 1e-9);
}

#[test]
fn accuracy_and_time_on_a_million_point_scan() {
    // Prints its numbers (run with --release --nocapture to measure); asserts the accuracy.
    let scene = room();
    let pts = scan_of(&scene, 1_000_000, 0.002, 12);
    let o = IcpOptions {
        max_correspondence_m: 0.3,
        max_iterations: 60,
        ..IcpOptions::default()
    };
    let start = std::time::Instant::now();
    let r = icp_point_to_plane(&pts, &scene, &Transform::identity(), &o).unwrap();
    let secs = start.elapsed().as_secs_f64();
    let (deg, t_m, d_m) = errors(&r, &pts);
    eprintln!(
        "icp: {} scan points, {} used, {} iterations, converged {}, {:.3} s; \
         error {:.5}° / {:.4} mm translation / {:.4} mm max displacement; \
         rms {:.3} → {:.3} mm, inliers {:.3}, condition {:.1}",
        pts.len(),
        r.points_used,
        r.iterations,
        r.converged,
        secs,
        deg,
        t_m * 1e3,
        d_m * 1e3,
        r.rms_before_m * 1e3,
        r.rms_after_m * 1e3,
        r.inlier_fraction,
        r.condition_number
    );
    assert!(d_m < 5e-4 && r.converged && !r.degenerate, "{r:?}");
}

proptest::proptest! {
    #![proptest_config(proptest::prelude::ProptestConfig::with_cases(8))]
    #[test]
    fn small_random_misalignments_are_recovered(
        axis in proptest::array::uniform3(-1.0f64..1.0),
        deg in -1.5f64..1.5,
        shift in proptest::array::uniform3(-0.02f64..0.02),
        seed in 0u64..1000,
    ) {
        proptest::prop_assume!(norm(axis) > 1e-3);
        let scene = room();
        let t = Transform::from_axis_angle(axis, deg.to_radians(), shift);
        let mut rng = Rng::new(seed);
        let inv = t.inverse();
        let pts: Vec<V3> = scene.sample(4_000, &mut rng).into_iter().map(|p| inv.apply(p)).collect();
        let r = icp_point_to_plane(&pts, &scene, &Transform::identity(), &opts()).unwrap();
        proptest::prop_assert!(r.transform.max_displacement_m(&t, &pts) < 1e-5, "{:?}", r);
        proptest::prop_assert!(r.converged && !r.degenerate);
    }
}
