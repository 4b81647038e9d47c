//! Bad input to [`super::build`]: options, tolerances, point results and meshes, each error
//! naming what is wrong and where.

use super::{PointResult, ReportOptions};
use crate::geom::V3;
use crate::model::Model;
use rayon::prelude::*;

/// Why a report could not be built. Every variant names what is wrong and where.
#[derive(Debug, Clone, PartialEq)]
#[non_exhaustive]
pub enum ReportError {
    /// A [`ReportOptions`] field is out of range.
    BadOption {
        /// Field name.
        name: &'static str,
        /// Its value.
        value: f64,
        /// What it must be.
        expected: &'static str,
    },
    /// A class tolerance (or the default) is not a finite number > 0.
    BadTolerance {
        /// Class key, or `default_m`.
        class: String,
        /// Its value, metres.
        value: f64,
    },
    /// A point result names an element the model does not have.
    ElementOutOfRange {
        /// Index of the point result.
        index: usize,
        /// Element index it names.
        element: u32,
        /// Elements in the model.
        elements: usize,
    },
    /// A point result names a triangle its element does not have.
    TriangleOutOfRange {
        /// Index of the point result.
        index: usize,
        /// GlobalId of the element.
        element: String,
        /// Triangle index it names.
        triangle: u32,
        /// Triangles in the element's mesh.
        triangles: usize,
    },
    /// A point result holds NaN or infinity.
    NonFinite {
        /// Index of the point result.
        index: usize,
        /// `point`, `surface` or `signed_m`.
        field: &'static str,
    },
    /// An element's mesh is broken.
    BadMesh {
        /// GlobalId of the element.
        element: String,
        /// Triangle index.
        triangle: usize,
        /// What is wrong.
        what: String,
    },
}

impl ReportError {
    /// Stable error code.
    pub fn code(&self) -> &'static str {
        match self {
            ReportError::BadOption { .. } => "report.bad_option",
            ReportError::BadTolerance { .. } => "report.bad_tolerance",
            ReportError::ElementOutOfRange { .. } => "report.element_out_of_range",
            ReportError::TriangleOutOfRange { .. } => "report.triangle_out_of_range",
            ReportError::NonFinite { .. } => "report.non_finite",
            ReportError::BadMesh { .. } => "report.bad_mesh",
        }
    }
}

impl std::fmt::Display for ReportError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            ReportError::BadOption {
                name,
                value,
                expected,
            } => write!(f, "report option {name} = {value}: must be {expected}"),
            ReportError::BadTolerance { class, value } => {
                write!(f, "tolerance for {class} = {value} m: must be a finite number > 0")
            }
            ReportError::ElementOutOfRange {
                index,
                element,
                elements,
            } => write!(
                f,
                "point result #{index}: element {element} out of range (model has {elements} elements)"
            ),
            ReportError::TriangleOutOfRange {
                index,
                element,
                triangle,
                triangles,
            } => write!(
                f,
                "point result #{index}: triangle {triangle} out of range (element {element} has {triangles} triangles)"
            ),
            ReportError::NonFinite { index, field } => {
                write!(f, "point result #{index}: {field} is not finite")
            }
            ReportError::BadMesh {
                element,
                triangle,
                what,
            } => write!(f, "element {element}, triangle {triangle}: {what}"),
        }
    }
}

impl std::error::Error for ReportError {}

pub(crate) fn check_options(opts: &ReportOptions) -> Result<(), ReportError> {
    let positive = |name: &'static str, value: f64| {
        if value.is_finite() && value > 0.0 {
            Ok(())
        } else {
            Err(ReportError::BadOption {
                name,
                value,
                expected: "a finite number > 0",
            })
        }
    };
    positive("threshold_m", opts.threshold_m)?;
    positive("cluster_link_m", opts.cluster_link_m)?;
    if !(0.0..=1.0).contains(&opts.min_coverage) {
        return Err(ReportError::BadOption {
            name: "min_coverage",
            value: opts.min_coverage,
            expected: "a share between 0 and 1",
        });
    }
    let t = &opts.tolerances;
    let tols = std::iter::once(("default_m", t.default_m))
        .chain(t.by_class.iter().map(|(k, &v)| (k.as_str(), v)));
    for (class, value) in tols {
        if !(value.is_finite() && value > 0.0) {
            return Err(ReportError::BadTolerance {
                class: class.to_string(),
                value,
            });
        }
    }
    Ok(())
}

pub(crate) fn check_results(model: &Model, results: &[PointResult]) -> Result<(), ReportError> {
    let finite = |v: V3| v.iter().all(|c| c.is_finite());
    let bad = results.par_iter().enumerate().find_first(|(_, r)| {
        !finite(r.point)
            || !finite(r.surface)
            || !r.signed_m.is_finite()
            || r.element.is_some_and(|e| {
                model
                    .elements
                    .get(e as usize)
                    .is_none_or(|el| r.triangle as usize >= el.mesh.triangles.len())
            })
    });
    let Some((index, r)) = bad else {
        return Ok(());
    };
    let err = if !finite(r.point) {
        ReportError::NonFinite {
            index,
            field: "point",
        }
    } else if !finite(r.surface) {
        ReportError::NonFinite {
            index,
            field: "surface",
        }
    } else if !r.signed_m.is_finite() {
        ReportError::NonFinite {
            index,
            field: "signed_m",
        }
    } else {
        let e = r.element.unwrap_or(0);
        match model.elements.get(e as usize) {
            None => ReportError::ElementOutOfRange {
                index,
                element: e,
                elements: model.elements.len(),
            },
            Some(el) => ReportError::TriangleOutOfRange {
                index,
                element: el.global_id.clone(),
                triangle: r.triangle,
                triangles: el.mesh.triangles.len(),
            },
        }
    };
    Err(err)
}
