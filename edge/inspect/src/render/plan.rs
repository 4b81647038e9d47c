//! The top-down plan: footprints filled by verdict, outlines, numbered cluster circles.

use super::canvas::{Canvas, Rgb, INK};
use super::heatmap::{fit_bounds, marker, MARKER};
use super::raster::{LabelMap, Projection, Rect, NONE};
use super::{fit_text, fmt_signed_mm, no_data, scale_bar, side_px, swatch, Metrics, RenderOptions};
use crate::model::Model;
use crate::report::Report;
use std::collections::BTreeMap;

/// Verdict `pass`.
pub(crate) const PASS: Rgb = [150, 215, 150];
/// Verdict `fail`.
pub(crate) const FAIL: Rgb = [225, 55, 45];
/// Verdict `missing` (not built where the design has it).
pub(crate) const MISSING: Rgb = [150, 60, 200];
/// Verdict `not_scanned` (with [`HATCH`] lines).
pub(crate) const NOT_SCANNED: Rgb = [210, 210, 210];
/// The hatch over `not_scanned`.
pub(crate) const HATCH: Rgb = [140, 140, 140];
/// Elements the report does not list.
pub(crate) const UNLISTED: Rgb = [240, 240, 240];
/// Opacity of slab and roof fills (walls and columns are opaque).
pub(crate) const SLAB_ALPHA: f64 = 0.45;
/// Clusters listed under the legend at most.
const MAX_LISTED: usize = 8;

/// True for classes drawn first and paler (slabs, roofs, coverings).
pub(crate) fn is_floor_like(class: &str) -> bool {
    let k = class.to_ascii_lowercase();
    k.starts_with("ifcslab") || k.starts_with("ifcroof") || k.starts_with("ifccovering")
}

/// Element indices in paint order: slabs and roofs first, then the rest, each in model order.
pub(crate) fn paint_order(model: &Model) -> Vec<usize> {
    let n = model.elements.len();
    let floor = (0..n).filter(|&i| is_floor_like(&model.elements[i].class));
    let rest = (0..n).filter(|&i| !is_floor_like(&model.elements[i].class));
    floor.chain(rest).collect()
}

/// Draws the plan canvas.
pub(crate) fn draw(model: &Model, report: &Report, opts: &RenderOptions) -> Canvas {
    let side = side_px(opts);
    let m = Metrics::for_side(side);
    let listed = report.clusters.len().min(MAX_LISTED);
    let title_h = m.margin + 2 * m.line + m.margin / 2;
    let more = usize::from(report.clusters.len() > listed) as i64;
    let legend_h = m.margin + (2 + listed as i64 + more) * m.line + m.margin;
    let bounds = model.bbox();
    let side_i = side as i64;

    // Canvas: the model's aspect within side × side, never narrower than the legend needs.
    let max_w = side_i - 2 * m.margin;
    let max_h = (side_i - title_h - legend_h - 2 * m.margin).max(side_i / 4);
    let (draw_w, draw_h) = if bounds.is_empty() {
        (max_w, max_h.min(side_i / 2))
    } else {
        let pad = 0.03 * (bounds.max[0] - bounds.min[0]).max(bounds.max[1] - bounds.min[1]);
        let ex = (bounds.max[0] - bounds.min[0] + 2.0 * pad).max(1e-6);
        let ey = (bounds.max[1] - bounds.min[1] + 2.0 * pad).max(1e-6);
        let s = (max_w as f64 / ex).min(max_h as f64 / ey);
        (
            ((ex * s).round() as i64).max(1),
            ((ey * s).round() as i64).max(1),
        )
    };
    let w = (draw_w + 2 * m.margin)
        .max(side_i.min(m.chars(64)))
        .min(side_i);
    let h = (title_h + draw_h + m.margin + legend_h).min(side_i);
    let mut c = Canvas::new(w as u32, h as u32);
    let area = Rect {
        x: (w - draw_w) / 2,
        y: title_h,
        w: draw_w,
        h: draw_h,
    };
    let view = fit_bounds(&bounds, area);

    // Footprints by verdict.
    let verdict: BTreeMap<&str, &str> = report
        .elements
        .iter()
        .rev()
        .map(|e| (e.global_id.as_str(), e.verdict))
        .collect();
    let mut labels = LabelMap::new(area);
    for i in paint_order(model) {
        labels.paint_mesh(&model.elements[i].mesh, Projection::Plan, &view, i as u32);
    }
    for y in area.y..area.y + area.h {
        for x in area.x..area.x + area.w {
            let l = labels.get(x, y);
            if l == NONE {
                continue;
            }
            let e = &model.elements[l as usize];
            let v = verdict.get(e.global_id.as_str()).copied();
            let mut fill = match v {
                Some("pass") => PASS,
                Some("fail") => FAIL,
                Some("missing") => MISSING,
                Some(_) => NOT_SCANNED,
                None => UNLISTED,
            };
            if matches!(v, Some(s) if s != "pass" && s != "fail" && s != "missing")
                && (x + y).rem_euclid(6) == 0
            {
                fill = HATCH;
            }
            let floor = is_floor_like(&e.class);
            if labels.is_border(x, y) {
                c.set(x, y, if floor { [110, 110, 110] } else { INK });
            } else if floor {
                c.blend(x, y, fill, SLAB_ALPHA);
            } else {
                c.set(x, y, fill);
            }
        }
    }
    if model.elements.is_empty() {
        no_data(&mut c, area, "no data: no design elements", &m);
    }

    // Clusters.
    for (n, cl) in report.clusters.iter().enumerate() {
        let r_m = (cl.area_m2.max(0.0) / std::f64::consts::PI).sqrt();
        let (x, y) = view.to_px(cl.centroid[0], cl.centroid[1]);
        marker(&mut c, x, y, r_m * view.px_per_m, &format!("{}", n + 1), &m);
    }

    // Title.
    let count = |v: &str| report.elements.iter().filter(|e| e.verdict == v).count();
    let source = if model.source.is_empty() {
        String::new()
    } else {
        format!(" - {}", model.source)
    };
    let l1 = format!(
        "Plan{source} - {} elements (top view, X right, Y up)",
        model.elements.len()
    );
    c.text(
        m.margin,
        m.margin,
        &fit_text(&l1, w - 2 * m.margin, &m),
        m.scale,
        INK,
    );
    let l2 = format!(
        "pass {}  fail {}  missing {}  not scanned {}  |  compliant {:.1} %  |  coverage {:.1} %  |  {} clusters",
        count("pass"),
        count("fail"),
        count("missing"),
        count("not_scanned"),
        report.compliant_pct,
        report.coverage_pct,
        report.clusters.len()
    );
    c.text(
        m.margin,
        m.margin + m.line,
        &fit_text(&l2, w - 2 * m.margin, &m),
        m.scale,
        INK,
    );

    // Legend: swatches and scale bar, then the cluster list.
    let ly = title_h + draw_h + m.margin;
    let mut x = m.margin;
    x = swatch(&mut c, x, ly, PASS, "pass", &m);
    x = swatch(&mut c, x, ly, FAIL, "fail", &m);
    x = swatch(&mut c, x, ly, MISSING, "missing", &m);
    let s = (7 * m.scale) as i64;
    c.fill_rect(x, ly, 2 * s, s, NOT_SCANNED);
    for yy in ly..ly + s {
        for xx in x..x + 2 * s {
            if (xx + yy).rem_euclid(6) == 0 {
                c.set(xx, yy, HATCH);
            }
        }
    }
    x = swatch_frame_label(&mut c, x, ly, "not scanned", &m);
    c.circle(x + s / 2, ly + s / 2, s / 2 + 1, m.scale as i64, MARKER);
    x = c.text(x + s + m.scale as i64 * 3, ly, "cluster", m.scale, INK) + m.margin * 2;
    if !bounds.is_empty() {
        scale_bar(
            &mut c,
            x,
            ly + s / 2,
            view.px_per_m,
            75.0 * m.scale as f64,
            &m,
        );
    }
    let by_id: BTreeMap<&str, usize> = model
        .elements
        .iter()
        .enumerate()
        .rev()
        .map(|(i, e)| (e.global_id.as_str(), i))
        .collect();
    for (n, cl) in report.clusters.iter().take(listed).enumerate() {
        let who = match cl.element.as_deref() {
            Some(g) => match by_id.get(g) {
                Some(&i) if !model.elements[i].name.is_empty() => {
                    format!("{} {}", model.elements[i].class, model.elements[i].name)
                }
                Some(&i) => format!("{} {g}", model.elements[i].class),
                None => g.to_string(),
            },
            None => "no element".to_string(),
        };
        let line = format!(
            "{}: median {} mm (peak {}), {:.3} m², {} - at ({:.2}, {:.2}, {:.2}) m",
            n + 1,
            fmt_signed_mm(cl.median_mm),
            fmt_signed_mm(cl.peak_mm),
            cl.area_m2,
            who,
            cl.centroid[0],
            cl.centroid[1],
            cl.centroid[2]
        );
        let y = ly + (n as i64 + 1) * m.line + m.margin / 2;
        c.text(
            m.margin,
            y,
            &fit_text(&line, w - 2 * m.margin, &m),
            m.scale,
            INK,
        );
    }
    if report.clusters.len() > listed {
        let y = ly + (listed as i64 + 1) * m.line + m.margin / 2;
        let more = format!("... and {} more clusters", report.clusters.len() - listed);
        c.text(m.margin, y, &more, m.scale, INK);
    }
    c
}

/// Frames an already filled swatch at `x` and writes its label; returns the next x.
fn swatch_frame_label(c: &mut Canvas, x: i64, y: i64, label: &str, m: &Metrics) -> i64 {
    let s = (7 * m.scale) as i64;
    c.stroke_rect(x, y, 2 * s, s, INK);
    c.text(x + 2 * s + m.scale as i64 * 3, y, label, m.scale, INK) + m.margin * 2
}
