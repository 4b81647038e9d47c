use super::super::Transform;
use super::Rng;
use crate::geom::{norm, sub};

fn close(a: [f64; 3], b: [f64; 3], tol: f64) -> bool {
    norm(sub(a, b)) <= tol
}

#[test]
fn compose_applies_right_then_left() {
    let a = Transform::from_axis_angle([0.0, 0.0, 1.0], 90f64.to_radians(), [1.0, 0.0, 0.0]);
    let b = Transform {
        scale: 2.0,
        ..Transform::from_axis_angle([1.0, 0.0, 0.0], 0.0, [0.0, 0.0, 3.0])
    };
    let p = [1.0, 2.0, 3.0];
    // b: (2, 4, 9); a: rotate 90° about z → (−4, 2, 9), + (1, 0, 0) → (−3, 2, 9).
    let ab = a.compose(&b);
    assert!(
        close(ab.apply(p), [-3.0, 2.0, 9.0], 1e-12),
        "{:?}",
        ab.apply(p)
    );
    assert!(close(ab.apply(p), a.apply(b.apply(p)), 1e-12));
    assert_eq!(ab.scale, 2.0);
}

#[test]
fn inverse_undoes_a_similarity() {
    let mut rng = Rng::new(7);
    for _ in 0..50 {
        let t = Transform {
            scale: rng.range(0.5, 2.0),
            ..Transform::from_axis_angle(
                rng.v3(-1.0, 1.0),
                rng.range(-3.0, 3.0),
                rng.v3(-100.0, 100.0),
            )
        };
        let p = rng.v3(-10.0, 10.0);
        assert!(close(t.inverse().apply(t.apply(p)), p, 1e-10));
        assert!(close(t.compose(&t.inverse()).apply(p), p, 1e-10));
    }
}

#[test]
fn rotation_angle_and_translation_norm() {
    for deg in [0.0, 1e-6, 0.001, 2.0, 45.0, 90.0, 179.0, 180.0] {
        let t = Transform::from_axis_angle([1.0, 2.0, -0.5], f64::to_radians(deg), [3.0, 4.0, 0.0]);
        assert!(
            (t.rotation_angle_deg() - deg).abs() < 1e-9,
            "{deg}: {}",
            t.rotation_angle_deg()
        );
        assert_eq!(t.translation_norm_m(), 5.0);
    }
    assert_eq!(Transform::identity().rotation_angle_rad(), 0.0);
    // A negative angle is the same rotation about the opposite axis: the angle is |θ|.
    let t = Transform::from_axis_angle([0.0, 0.0, 1.0], -0.3, [0.0; 3]);
    assert!((t.rotation_angle_rad() - 0.3).abs() < 1e-15);
}

#[test]
fn apply_vector_ignores_translation() {
    let t = Transform::from_axis_angle([0.0, 0.0, 1.0], 90f64.to_radians(), [5.0, 5.0, 5.0]);
    assert!(close(
        t.apply_vector([1.0, 0.0, 0.0]),
        [0.0, 1.0, 0.0],
        1e-15
    ));
}

#[test]
fn max_displacement_is_measured_on_the_points() {
    let a = Transform::identity();
    let b = Transform::from_axis_angle([0.0, 0.0, 1.0], 0.0, [0.0, 0.003, 0.004]);
    assert!((a.max_displacement_m(&b, &[[1.0, 2.0, 3.0], [0.0; 3]]) - 0.005).abs() < 1e-15);
    assert_eq!(a.max_displacement_m(&b, &[]), 0.0);
}
