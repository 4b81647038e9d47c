//! Point-to-plane ICP.
//!
//! Each iteration: transform the (evenly strided) sample of scan points by the current
//! estimate, find for each the closest design point and its normal within
//! `max_correspondence_m` (in parallel), weight the residuals `r = n · (q − c)` by the robust
//! rule, and solve the small-angle normal equations for the update `q ↦ q + ω × (q − q̄) + v`.
//! The rotational unknowns are scaled by the RMS lever arm `L` of the sample, so the 6×6 matrix
//! is unit-free and its condition number means something: above [`MAX_CONDITION`] the scene
//! leaves directions unconstrained (one plane, a corridor, parallel walls); those directions
//! get no update (minimum-norm solution), and the result says so (`degenerate`). The update is
//! applied as an exact rotation (`exp` of ω by Rodrigues) and the accumulated rotation is
//! re-orthonormalised by SVD after every step.

use super::transform::{orthonormalize, rodrigues};
use super::{IcpOptions, IcpResult, RegisterError, Robust, Transform};
use crate::geom::{cross, dot, norm, normalize, sub, SurfaceQuery, V3};
use nalgebra::{Matrix6, Vector3, Vector6};
use rayon::prelude::*;

/// Largest accepted condition number of the scaled 6×6 normal matrix; directions whose
/// eigenvalue is below `λ_max / MAX_CONDITION` are treated as unconstrained.
pub const MAX_CONDITION: f64 = 1e6;

/// Fewest correspondences an iteration needs (six unknowns).
const MIN_CORRESPONDENCES: usize = 6;

/// One scan point with its design correspondence.
#[derive(Debug, Clone, Copy)]
struct Corr {
    /// Transformed scan point.
    q: V3,
    /// Unit design normal at the closest point.
    n: V3,
    /// Signed point-to-plane residual, metres.
    r: f64,
}

/// The normal equations of one iteration, with what is needed to turn the solution back into a
/// transform.
#[derive(Debug)]
struct Normal {
    a: Matrix6<f64>,
    b: Vector6<f64>,
    /// Weighted centroid of the inliers (rotation centre of the update).
    center: V3,
    /// RMS lever arm about `center`, metres (scales the rotational unknowns).
    lever_m: f64,
    /// Largest lever arm, metres (bounds how far the update moves a point).
    lever_max_m: f64,
}

/// Refines `init` by point-to-plane ICP of `points` (scan frame) against `target`.
///
/// Errors: `invalid_options`, `invalid_transform` (init not finite or scale not positive),
/// `no_points`, `non_finite` (a sampled scan point is NaN or infinite; its index is named),
/// `no_overlap` (fewer than 6 sampled points lie within `max_correspondence_m` of the surface).
pub fn icp_point_to_plane(
    points: &[V3],
    target: &dyn SurfaceQuery,
    init: &Transform,
    opts: &IcpOptions,
) -> Result<IcpResult, RegisterError> {
    validate(init, opts)?;
    if points.is_empty() {
        return Err(err("no_points", "ICP: the scan has no points".into()));
    }
    let sample = subsample(points, opts.max_points)?;
    let mut t = *init;
    let mut corr = correspond(&sample, target, &t, opts.max_correspondence_m, 0)?;
    let (rms_before_m, _) = inlier_stats(&corr, &weights(&corr, &opts.robust));
    let mut iterations = 0;
    let mut converged = false;
    while iterations < opts.max_iterations {
        let w = weights(&corr, &opts.robust);
        let ne = normal_equations(&corr, &w);
        let (x, _, _) = solve(&ne);
        let omega = [x[0] / ne.lever_m, x[1] / ne.lever_m, x[2] / ne.lever_m];
        let v = [x[3], x[4], x[5]];
        let delta = update_transform(omega, v, ne.center);
        t = delta.compose(&t);
        t.rotation = super::transform::from_na(&orthonormalize(&t.rotation_na()));
        iterations += 1;
        let moved_m = norm(omega) * ne.lever_max_m + norm(v);
        corr = correspond(&sample, target, &t, opts.max_correspondence_m, iterations)?;
        if moved_m < opts.convergence_m {
            converged = true;
            break;
        }
    }
    let w = weights(&corr, &opts.robust);
    let (rms_after_m, inliers) = inlier_stats(&corr, &w);
    let (_, condition_number, unconstrained_dofs) = solve(&normal_equations(&corr, &w));
    Ok(IcpResult {
        transform: t,
        iterations,
        rms_before_m,
        rms_after_m,
        inlier_fraction: inliers as f64 / sample.len() as f64,
        converged,
        degenerate: unconstrained_dofs > 0,
        condition_number,
        unconstrained_dofs,
        points_used: sample.len(),
    })
}

fn err(code: &'static str, message: String) -> RegisterError {
    RegisterError { code, message }
}

fn validate(init: &Transform, opts: &IcpOptions) -> Result<(), RegisterError> {
    let bad = |what: String| Err(err("invalid_options", format!("ICP options: {what}")));
    if !(opts.max_correspondence_m.is_finite() && opts.max_correspondence_m > 0.0) {
        return bad(format!(
            "max_correspondence_m must be a positive length, got {}",
            opts.max_correspondence_m
        ));
    }
    if !(opts.convergence_m.is_finite() && opts.convergence_m >= 0.0) {
        return bad(format!(
            "convergence_m must be a non-negative length, got {}",
            opts.convergence_m
        ));
    }
    if opts.max_points < MIN_CORRESPONDENCES {
        return bad(format!(
            "max_points must be at least {MIN_CORRESPONDENCES}, got {}",
            opts.max_points
        ));
    }
    match opts.robust {
        Robust::None => {}
        Robust::Trim { fraction } if !(0.0..0.9).contains(&fraction) => {
            return bad(format!("trim fraction must be in [0, 0.9), got {fraction}"));
        }
        Robust::Huber { k_m: s } | Robust::Tukey { c_m: s } if !(s.is_finite() && s > 0.0) => {
            return bad(format!("robust scale must be a positive length, got {s}"));
        }
        _ => {}
    }
    let finite = init.rotation.iter().flatten().all(|x| x.is_finite())
        && init.translation.iter().all(|x| x.is_finite());
    if !(finite && init.scale.is_finite() && init.scale > 0.0) {
        return Err(err(
            "invalid_transform",
            "ICP: the initial transform is not finite or its scale is not positive".into(),
        ));
    }
    Ok(())
}

/// At most `max_points` points, evenly strided over the whole scan.
fn subsample(points: &[V3], max_points: usize) -> Result<Vec<V3>, RegisterError> {
    let n = points.len();
    let m = n.min(max_points);
    let mut out = Vec::with_capacity(m);
    for i in 0..m {
        let idx = (i as u128 * n as u128 / m as u128) as usize;
        let p = points[idx];
        if !p.iter().all(|x| x.is_finite()) {
            return Err(err(
                "non_finite",
                format!("ICP: scan point {idx} has a non-finite coordinate"),
            ));
        }
        out.push(p);
    }
    Ok(out)
}

/// Correspondences of the sample under `t` (order kept, points without one dropped).
fn correspond(
    sample: &[V3],
    target: &dyn SurfaceQuery,
    t: &Transform,
    max_m: f64,
    iteration: usize,
) -> Result<Vec<Corr>, RegisterError> {
    let corr: Vec<Corr> = sample
        .par_iter()
        .filter_map(|&p| {
            let q = t.apply(p);
            let (c, n) = target.closest(q, max_m)?;
            let n = normalize(n);
            // A zero or NaN normal gives no plane to fit against.
            if norm(n).is_nan() || norm(n) < 0.5 {
                return None;
            }
            Some(Corr {
                q,
                n,
                r: dot(n, sub(q, c)),
            })
        })
        .collect();
    if corr.len() < MIN_CORRESPONDENCES {
        return Err(err(
            "no_overlap",
            format!(
                "ICP iteration {iteration}: only {} of {} sampled scan points lie within {:.1} mm \
                 of the design surface (at least {MIN_CORRESPONDENCES} are needed); the initial \
                 alignment is off or the scan does not overlap the model",
                corr.len(),
                sample.len(),
                max_m * 1e3
            ),
        ));
    }
    Ok(corr)
}

/// Robust weight per correspondence (0 = rejected).
fn weights(corr: &[Corr], robust: &Robust) -> Vec<f64> {
    match *robust {
        Robust::None => vec![1.0; corr.len()],
        Robust::Trim { fraction } => {
            let keep = ((corr.len() as f64) * (1.0 - fraction)).ceil() as usize;
            let keep = keep.clamp(MIN_CORRESPONDENCES.min(corr.len()), corr.len());
            let mut abs: Vec<f64> = corr.iter().map(|c| c.r.abs()).collect();
            let (_, &mut bound, _) = abs.select_nth_unstable_by(keep - 1, f64::total_cmp);
            corr.iter()
                .map(|c| if c.r.abs() <= bound { 1.0 } else { 0.0 })
                .collect()
        }
        Robust::Huber { k_m } => corr
            .iter()
            .map(|c| {
                let a = c.r.abs();
                if a <= k_m {
                    1.0
                } else {
                    k_m / a
                }
            })
            .collect(),
        Robust::Tukey { c_m } => corr
            .iter()
            .map(|c| {
                let u = c.r / c_m;
                if u.abs() < 1.0 {
                    (1.0 - u * u).powi(2)
                } else {
                    0.0
                }
            })
            .collect(),
    }
}

/// RMS residual of the inliers (weight > 0) and their count.
fn inlier_stats(corr: &[Corr], w: &[f64]) -> (f64, usize) {
    let (mut s, mut k) = (0.0, 0usize);
    for (c, &wi) in corr.iter().zip(w) {
        if wi > 0.0 {
            s += c.r * c.r;
            k += 1;
        }
    }
    ((s / k.max(1) as f64).sqrt(), k)
}

fn normal_equations(corr: &[Corr], w: &[f64]) -> Normal {
    let mut wsum = 0.0;
    let mut center = [0.0; 3];
    for (c, &wi) in corr.iter().zip(w) {
        wsum += wi;
        for (ck, qk) in center.iter_mut().zip(c.q) {
            *ck += wi * qk;
        }
    }
    let wsum = wsum.max(f64::MIN_POSITIVE);
    let center = center.map(|x| x / wsum);
    let (mut l2, mut lmax) = (0.0, 0.0f64);
    for (c, &wi) in corr.iter().zip(w) {
        let d = norm(sub(c.q, center));
        if wi > 0.0 {
            l2 += wi * d * d;
            lmax = lmax.max(d);
        }
    }
    let lever_m = (l2 / wsum).sqrt().max(1e-9);
    let mut a = Matrix6::zeros();
    let mut b = Vector6::zeros();
    for (c, &wi) in corr.iter().zip(w) {
        if wi == 0.0 {
            continue;
        }
        let m = cross(sub(c.q, center), c.n);
        let j = Vector6::new(
            m[0] / lever_m,
            m[1] / lever_m,
            m[2] / lever_m,
            c.n[0],
            c.n[1],
            c.n[2],
        );
        a += wi * j * j.transpose();
        b += (wi * c.r) * j;
    }
    Normal {
        a,
        b,
        center,
        lever_m,
        lever_max_m: lmax,
    }
}

/// Solves `A x = −b`: Cholesky when well conditioned, else the minimum-norm solution over the
/// constrained eigen-directions. Returns x, the condition number and how many directions
/// were left out.
fn solve(ne: &Normal) -> (Vector6<f64>, f64, usize) {
    let eig = ne.a.symmetric_eigen();
    let lmax = eig.eigenvalues.max();
    let lmin = eig.eigenvalues.min();
    let cond = if lmin > 0.0 {
        lmax / lmin
    } else {
        f64::INFINITY
    };
    if lmax.is_nan() || lmax <= 0.0 {
        return (Vector6::zeros(), f64::INFINITY, 6);
    }
    if cond <= MAX_CONDITION {
        if let Some(ch) = ne.a.cholesky() {
            return (-ch.solve(&ne.b), cond, 0);
        }
    }
    let mut x = Vector6::zeros();
    let mut dropped = 0;
    for i in 0..6 {
        let l = eig.eigenvalues[i];
        let e = eig.eigenvectors.column(i);
        if l * MAX_CONDITION < lmax {
            dropped += 1;
            continue;
        }
        x -= e * (e.dot(&ne.b) / l);
    }
    (x, cond, dropped)
}

/// `q ↦ exp(ω)(q − c) + c + v` as a transform.
fn update_transform(omega: V3, v: V3, c: V3) -> Transform {
    let r = Transform {
        rotation: rodrigues(omega),
        translation: [0.0; 3],
        scale: 1.0,
    };
    let rc = r.rotation_na() * Vector3::from(c);
    Transform {
        translation: [
            c[0] + v[0] - rc[0],
            c[1] + v[1] - rc[1],
            c[2] + v[2] - rc[2],
        ],
        ..r
    }
}
