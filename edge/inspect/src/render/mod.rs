//! Images: `heatmap.png` (deviation colours with a legend: green ≤ threshold, yellow ≤ 2×,
//! red ≥ 4×) and a top-down plan PNG with element outlines, verdicts and clusters.
//!
//! Both are RGB8 PNGs on a white background, drawn with our own 5×7 pixel font (scaled ×2
//! from 640 px up) and no anti-aliasing. Output is deterministic: the same input gives the
//! same bytes.
//!
//! | file | what |
//! |---|---|
//! | `heatmap.rs` | plan of all points by deviation class, elevation tiles of the worst elements, legend |
//! | `tiles.rs` | the heatmap's elevation tiles: choice, grid, frames, viewing side |
//! | `plan.rs` | design footprints filled by verdict, outlines, numbered cluster circles, legend |
//! | `colour.rs` | the colour scale (by \|deviation\|; the sign is in the labels) |
//! | `raster.rs` | world → pixel views, triangle rasterisation, label maps, element planes |
//! | `canvas.rs` | RGB8 canvas, lines, circles, text, PNG encoding |
//! | `font.rs` | the glyph table |
//!
//! Conventions: plan views are top-down orthographic, world X right and Y up (image v down);
//! elevation tiles put `u` along the element horizontally and `z` up, seen from the side its
//! points lie on (so a wall scanned from inside reads left to right as seen from inside). Non-finite coordinates or
//! deviations are skipped, a non-positive or non-finite threshold falls back to 10 mm (the
//! title states the threshold used), and `max_side_px` is clamped to 160..=16384.

mod canvas;
mod colour;
mod font;
mod heatmap;
mod plan;
mod raster;
#[cfg(test)]
mod tests;
mod tiles;

use crate::model::Model;
use crate::report::{PointResult, Report};
use canvas::{Canvas, Rgb, INK, WHITE};

/// Image settings.
#[derive(Debug, Clone, PartialEq)]
pub struct RenderOptions {
    /// Longest image side, pixels.
    pub max_side_px: u32,
    /// Colour-scale threshold, metres.
    pub threshold_m: f64,
}

impl Default for RenderOptions {
    fn default() -> Self {
        RenderOptions {
            max_side_px: 1600,
            threshold_m: 0.010,
        }
    }
}

/// `heatmap.png`: PNG bytes.
///
/// Layout, top to bottom: a title (overall compliant %, coverage %, point count, threshold,
/// max); then on the left a top-down plan of every point coloured by its deviation class (per
/// pixel the point of largest |deviation| wins, so defects stand out; points attributed to no
/// element are grey when the model has elements) over faint element outlines, with numbered
/// cluster circles; on the right up to [`MAX_TILES`] elevation tiles, worst first, one per
/// element that fails or holds a cluster; at the bottom the colour bar and a scale bar.
/// The canvas is `max_side_px` wide and 3/4 of that high.
pub fn heatmap_png(
    model: &Model,
    results: &[PointResult],
    report: &Report,
    opts: &RenderOptions,
) -> Vec<u8> {
    heatmap::draw(model, results, report, opts).0.encode_png()
}

/// The top-down plan: PNG bytes.
///
/// Each element's footprint (its projected triangles) is filled by verdict — pass light
/// green, fail red, `not_scanned` light grey with a hatch — slabs and roofs first and paler so
/// walls and columns drawn over them stay visible; footprints are outlined, clusters are
/// numbered circles of radius √(area/π) at their centroids, listed under the legend. The
/// longest side is at most `max_side_px`. `results` is not read: the plan shows the design and
/// the report.
pub fn plan_png(
    model: &Model,
    results: &[PointResult],
    report: &Report,
    opts: &RenderOptions,
) -> Vec<u8> {
    let _ = results;
    plan::draw(model, report, opts).encode_png()
}

/// Most elevation tiles on the heatmap.
pub const MAX_TILES: usize = 12;

/// Text scale, margin and line height for a canvas whose longest side is `side` pixels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Metrics {
    /// Glyph pixel size.
    pub scale: u32,
    /// Margin, pixels.
    pub margin: i64,
    /// Line height, pixels.
    pub line: i64,
}

impl Metrics {
    pub(crate) fn for_side(side: u32) -> Metrics {
        let scale = if side >= 640 { 2 } else { 1 };
        Metrics {
            scale,
            margin: 6 * scale as i64,
            line: (font::LINE_H * scale) as i64 + 2,
        }
    }
    /// Width of `n` characters, pixels.
    pub(crate) fn chars(&self, n: usize) -> i64 {
        (n as u32 * font::ADVANCE_X * self.scale) as i64
    }
}

/// The clamped longest side.
pub(crate) fn side_px(opts: &RenderOptions) -> u32 {
    opts.max_side_px.clamp(160, 16384)
}

/// The threshold used for colours: `opts.threshold_m`, or 10 mm when it is not a positive
/// finite number.
pub(crate) fn threshold_m(opts: &RenderOptions) -> f64 {
    if opts.threshold_m.is_finite() && opts.threshold_m > 0.0 {
        opts.threshold_m
    } else {
        0.010
    }
}

/// Millimetres for labels: whole numbers without decimals, else one decimal.
pub(crate) fn fmt_mm(mm: f64) -> String {
    if !mm.is_finite() {
        "-".to_string()
    } else if (mm - mm.round()).abs() < 1e-9 {
        format!("{mm:.0}")
    } else {
        format!("{mm:.1}")
    }
}

/// A signed millimetre value with its sign (`+12.0`, `-3.5`).
pub(crate) fn fmt_signed_mm(mm: f64) -> String {
    if mm.is_finite() && mm > 0.0 {
        format!("+{mm:.1}")
    } else if mm.is_finite() {
        format!("{mm:.1}")
    } else {
        "-".to_string()
    }
}

/// `text` cut to at most `max_px` wide at `m.scale` (ending in `..` when cut).
pub(crate) fn fit_text(text: &str, max_px: i64, m: &Metrics) -> String {
    let n = text.chars().count();
    let fits = |k: usize| m.chars(k) <= max_px + m.scale as i64;
    if fits(n) {
        return text.to_string();
    }
    let mut k = n;
    while k > 0 && !fits(k + 2) {
        k -= 1;
    }
    let mut s: String = text.chars().take(k).collect();
    s.push_str("..");
    s
}

/// A round length (1, 2 or 5 × 10ᵏ metres) close to `target_m`, and its label.
pub(crate) fn nice_length(target_m: f64) -> (f64, String) {
    if !(target_m.is_finite() && target_m > 0.0) {
        return (1.0, "1 m".to_string());
    }
    let k = target_m.log10().floor();
    let base = 10f64.powf(k);
    let f = target_m / base;
    let step = if f >= 5.0 {
        5.0
    } else if f >= 2.0 {
        2.0
    } else {
        1.0
    };
    let len = step * base;
    let label = if len >= 1.0 {
        format!("{len:.0} m")
    } else if len >= 0.01 {
        format!("{:.0} cm", len * 100.0)
    } else {
        format!("{:.0} mm", len * 1000.0)
    };
    (len, label)
}

/// Draws a scale bar for `px_per_m` with its left end at (`x`, `y`), aiming at `target_px`
/// long; returns the x just past its label.
pub(crate) fn scale_bar(
    c: &mut Canvas,
    x: i64,
    y: i64,
    px_per_m: f64,
    target_px: f64,
    m: &Metrics,
) -> i64 {
    if !(px_per_m.is_finite() && px_per_m > 0.0) {
        return x;
    }
    let (len_m, label) = nice_length(target_px / px_per_m);
    let len_px = (len_m * px_per_m).round().max(1.0) as i64;
    let t = m.scale as i64 * 2;
    // Two-tone bar: black and white halves, framed, with end ticks.
    c.fill_rect(x, y, len_px, t, INK);
    c.fill_rect(x + len_px / 2, y + 1, len_px - len_px / 2 - 1, t - 2, WHITE);
    c.stroke_rect(x, y, len_px, t, INK);
    c.fill_rect(x, y - t, 1.max(m.scale as i64), 2 * t, INK);
    c.fill_rect(
        x + len_px - m.scale as i64,
        y - t,
        1.max(m.scale as i64),
        2 * t,
        INK,
    );
    let lx = x + len_px + m.margin;
    c.text(
        lx,
        y + t / 2 - (font::GLYPH_H * m.scale) as i64 / 2,
        &label,
        m.scale,
        INK,
    )
}

/// A "no data" note centred in the rectangle.
pub(crate) fn no_data(c: &mut Canvas, r: raster::Rect, note: &str, m: &Metrics) {
    let w = m.chars(note.chars().count());
    let x = r.x + (r.w - w) / 2;
    let y = r.y + (r.h - m.line) / 2;
    c.label(x, y, note, m.scale, INK, [235, 235, 235]);
}

/// A swatch followed by its label; returns the x past the label plus a gap.
pub(crate) fn swatch(c: &mut Canvas, x: i64, y: i64, colour: Rgb, label: &str, m: &Metrics) -> i64 {
    let s = (font::GLYPH_H * m.scale) as i64;
    c.fill_rect(x, y, s * 2, s, colour);
    c.stroke_rect(x, y, s * 2, s, INK);
    let end = c.text(x + s * 2 + m.scale as i64 * 3, y, label, m.scale, INK);
    end + m.margin * 2
}
