//! Closed-form least-squares fit of the control points: Kabsch (rigid) and Umeyama (with a
//! uniform scale), by the SVD of the 3×3 cross-covariance, with the determinant fix so the
//! result is always a proper rotation (never a reflection).

use super::parse::{too_few, MIN_CONTROL_POINTS};
use super::transform::from_na;
use super::{ControlPair, Fit, RegisterError, Transform};
use crate::geom::{norm, sub};
use nalgebra::{Matrix3, Vector3};

/// A point set is refused as collinear when its spread across its best-fit line is below this
/// share of its spread along it (second over first singular value of the centred points).
pub const COLLINEAR_RATIO: f64 = 1e-3;

/// Least-squares fit of scan → design from ≥ 3 non-collinear pairs (Kabsch; Umeyama with
/// `with_scale`).
///
/// Errors: `too_few_control_points`, `non_finite` (a coordinate is NaN or infinite),
/// `degenerate_control_points` (the scan or the design markers are coincident or lie on one
/// line, so a rotation about that line is undetermined).
pub fn fit_control_points(pairs: &[ControlPair], with_scale: bool) -> Result<Fit, RegisterError> {
    if pairs.len() < MIN_CONTROL_POINTS {
        return Err(too_few(pairs.len(), "control-point fit"));
    }
    if let Some(p) = pairs
        .iter()
        .find(|p| p.scan.iter().chain(&p.design).any(|x| !x.is_finite()))
    {
        return Err(RegisterError {
            code: "non_finite",
            message: format!("control point {} has a non-finite coordinate", p.name),
        });
    }
    let n = pairs.len() as f64;
    let scan: Vec<Vector3<f64>> = pairs.iter().map(|p| Vector3::from(p.scan)).collect();
    let design: Vec<Vector3<f64>> = pairs.iter().map(|p| Vector3::from(p.design)).collect();
    let cs = scan.iter().sum::<Vector3<f64>>() / n;
    let cd = design.iter().sum::<Vector3<f64>>() / n;
    check_spread(&scan, &cs, "scan")?;
    check_spread(&design, &cd, "design")?;

    // H = Σ (d − c_d)(s − c_s)ᵀ; R maximises tr(Rᵀ H).
    let mut h = Matrix3::zeros();
    let mut var_s = 0.0;
    for (s, d) in scan.iter().zip(&design) {
        let (s, d) = (s - cs, d - cd);
        h += d * s.transpose();
        var_s += s.norm_squared();
    }
    let svd = h.svd(true, true);
    let (Some(u), Some(vt)) = (svd.u, svd.v_t) else {
        return Err(degenerate(
            "the SVD of the cross-covariance did not converge".into(),
        ));
    };
    // Singular values are sorted descending, so the sign fix goes on the smallest.
    let sign = if (u * vt).determinant() < 0.0 {
        -1.0
    } else {
        1.0
    };
    let dm = Vector3::new(1.0, 1.0, sign);
    let r = u * Matrix3::from_diagonal(&dm) * vt;
    let scale = if with_scale {
        svd.singular_values.dot(&dm) / var_s
    } else {
        1.0
    };
    if !(scale.is_finite() && scale > 0.0) {
        return Err(degenerate(format!(
            "the fitted scale {scale} is not positive; the design markers do not match the scan markers"
        )));
    }
    let t = cd - scale * (r * cs);
    let transform = Transform {
        rotation: from_na(&r),
        translation: [t[0], t[1], t[2]],
        scale,
    };
    Ok(fit_with(pairs, transform))
}

/// Residuals of `pairs` under a given `transform` (per pair `|T(scan) − design|`).
pub fn fit_with(pairs: &[ControlPair], transform: Transform) -> Fit {
    let residuals_m: Vec<f64> = pairs
        .iter()
        .map(|p| norm(sub(transform.apply(p.scan), p.design)))
        .collect();
    let n = residuals_m.len().max(1) as f64;
    let rms_m = (residuals_m.iter().map(|r| r * r).sum::<f64>() / n).sqrt();
    let max_m = residuals_m.iter().copied().fold(0.0, f64::max);
    Fit {
        transform,
        residuals_m,
        rms_m,
        max_m,
    }
}

impl Fit {
    /// Index and size of the largest residual (`None` for no pairs).
    pub fn worst(&self) -> Option<(usize, f64)> {
        self.residuals_m
            .iter()
            .copied()
            .enumerate()
            .fold(None, |best, (i, r)| match best {
                Some((_, b)) if b >= r => best,
                _ => Some((i, r)),
            })
    }
}

/// Refuses coincident or collinear marker sets.
fn check_spread(pts: &[Vector3<f64>], c: &Vector3<f64>, which: &str) -> Result<(), RegisterError> {
    let mut cov = Matrix3::zeros();
    for p in pts {
        let d = p - c;
        cov += d * d.transpose();
    }
    // Singular values of the centred point matrix are the square roots of cov's eigenvalues.
    let mut ev: Vec<f64> = cov
        .symmetric_eigenvalues()
        .iter()
        .map(|e| e.max(0.0).sqrt())
        .collect();
    ev.sort_by(|a, b| b.total_cmp(a));
    let n = (pts.len() as f64).sqrt();
    let (along_m, across_m) = (ev[0] / n, ev[1] / n);
    if along_m == 0.0 {
        return Err(degenerate(format!(
            "the {which} control points all coincide; at least 3 markers not on one line are needed"
        )));
    }
    if across_m <= COLLINEAR_RATIO * along_m {
        return Err(degenerate(format!(
            "the {which} control points are collinear: RMS spread {:.3} mm across their line, \
             {:.3} m along it; at least 3 markers not on one line are needed",
            across_m * 1e3,
            along_m
        )));
    }
    Ok(())
}

fn degenerate(message: String) -> RegisterError {
    RegisterError {
        code: "degenerate_control_points",
        message,
    }
}
