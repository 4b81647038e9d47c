//! The refusal policy: deviations are reported only when the registration is good enough.
//! Pure functions of the fit, so the pipeline's decision is unit-tested here.

use super::{ControlPair, Fit, IcpResult, RegisterError};

/// Checks the control-point fit against `bound_m`, the largest RMS residual the inspection
/// accepts (metres). `pairs` are the pairs the fit was made from (they name the worst marker).
///
/// Errors: `residual_exceeded` ("control-point RMS residual 3.2 mm exceeds the 2.0 mm bound
/// (worst: marker M3, 5.1 mm)"), `invalid_bound` (bound not finite or not positive),
/// `mismatched_pairs` (the fit has a different number of residuals than `pairs`).
pub fn check_residual(fit: &Fit, pairs: &[ControlPair], bound_m: f64) -> Result<(), RegisterError> {
    if !(bound_m.is_finite() && bound_m > 0.0) {
        return Err(RegisterError {
            code: "invalid_bound",
            message: format!("the residual bound must be a positive length, got {bound_m} m"),
        });
    }
    if fit.residuals_m.len() != pairs.len() {
        return Err(RegisterError {
            code: "mismatched_pairs",
            message: format!(
                "the fit has {} residuals but {} control points were given",
                fit.residuals_m.len(),
                pairs.len()
            ),
        });
    }
    // NaN never passes: the comparison is written so that it must hold.
    if fit.rms_m <= bound_m {
        return Ok(());
    }
    let worst = match fit.worst() {
        Some((i, r)) => format!(" (worst: marker {}, {:.1} mm)", pairs[i].name, r * 1e3),
        None => String::new(),
    };
    Err(RegisterError {
        code: "residual_exceeded",
        message: format!(
            "control-point RMS residual {:.1} mm exceeds the {:.1} mm bound{worst}",
            fit.rms_m * 1e3,
            bound_m * 1e3
        ),
    })
}

impl IcpResult {
    /// `Ok` when every degree of freedom was constrained by the scene; else
    /// `degenerate_geometry`, naming how many directions the scene left free.
    pub fn require_well_constrained(&self) -> Result<(), RegisterError> {
        if !self.degenerate {
            return Ok(());
        }
        Err(RegisterError {
            code: "degenerate_geometry",
            message: format!(
                "ICP: the scanned surfaces leave {} of 6 degrees of freedom unconstrained \
                 (condition number {:.3e}); those were kept from the initial transform. \
                 Scan more differently oriented surfaces or rely on the control points",
                self.unconstrained_dofs, self.condition_number
            ),
        })
    }
}
