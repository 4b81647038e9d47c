use super::super::{check_residual, fit_control_points, ControlPair, Fit, Transform};

fn fit_of(residuals_m: &[f64]) -> Fit {
    let n = residuals_m.len() as f64;
    Fit {
        transform: Transform::identity(),
        residuals_m: residuals_m.to_vec(),
        rms_m: (residuals_m.iter().map(|r| r * r).sum::<f64>() / n).sqrt(),
        max_m: residuals_m.iter().copied().fold(0.0, f64::max),
    }
}

fn named(n: usize) -> Vec<ControlPair> {
    (1..=n)
        .map(|i| ControlPair {
            name: format!("M{i}"),
            scan: [0.0; 3],
            design: [0.0; 3],
        })
        .collect()
}

#[test]
fn residual_within_bound_passes() {
    assert_eq!(
        check_residual(&fit_of(&[0.001, 0.002, 0.0015]), &named(3), 0.002),
        Ok(())
    );
    // Exactly at the bound passes.
    let f = Fit {
        rms_m: 0.002,
        ..fit_of(&[0.002; 3])
    };
    assert_eq!(check_residual(&f, &named(3), 0.002), Ok(()));
}

#[test]
fn residual_exceeded_names_rms_bound_and_worst_marker() {
    // RMS of (1.0, 1.5, 5.1, 1.2) mm = 2.76 mm.
    let f = fit_of(&[0.0010, 0.0015, 0.0051, 0.0012]);
    let e = check_residual(&f, &named(4), 0.002).unwrap_err();
    assert_eq!(e.code, "residual_exceeded");
    assert_eq!(
        e.message,
        "control-point RMS residual 2.8 mm exceeds the 2.0 mm bound (worst: marker M3, 5.1 mm)"
    );
}

#[test]
fn nan_rms_does_not_pass() {
    let f = Fit {
        rms_m: f64::NAN,
        ..fit_of(&[0.001; 3])
    };
    assert_eq!(
        check_residual(&f, &named(3), 0.002).unwrap_err().code,
        "residual_exceeded"
    );
}

#[test]
fn bad_bound_and_mismatched_pairs_are_refused() {
    let f = fit_of(&[0.001; 3]);
    for b in [0.0, -1.0, f64::NAN, f64::INFINITY] {
        assert_eq!(
            check_residual(&f, &named(3), b).unwrap_err().code,
            "invalid_bound"
        );
    }
    let e = check_residual(&f, &named(4), 0.002).unwrap_err();
    assert_eq!(e.code, "mismatched_pairs");
    assert_eq!(
        e.message,
        "the fit has 3 residuals but 4 control points were given"
    );
}

#[test]
fn real_fit_with_one_bad_marker_is_refused_naming_it() {
    let mut pairs = named(5);
    let scan = [
        [0.0, 0.0, 0.0],
        [8.0, 0.0, 0.0],
        [0.0, 6.0, 0.0],
        [0.0, 0.0, 3.0],
        [8.0, 6.0, 3.0],
    ];
    for (p, s) in pairs.iter_mut().zip(scan) {
        p.scan = s;
        p.design = [s[0] + 100.0, s[1] + 200.0, s[2]];
    }
    pairs[3].design[0] += 0.02; // M4 knocked by 20 mm
    let fit = fit_control_points(&pairs, false).unwrap();
    let e = check_residual(&fit, &pairs, 0.002).unwrap_err();
    assert!(e.message.contains("(worst: marker M4,"), "{}", e.message);
}
