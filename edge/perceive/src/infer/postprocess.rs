//! The model's output decoded into boxes (the contract shared with the model trainer).
//!
//! Output `scores`: float32 `[N, 4, H/s, W/s]`, per-cell softmax probabilities of
//! 0 background, 1 `surface_void`, 2 `misalignment`, 3 `rebar_exposure`; the stride `s` is
//! derived from the shapes (`s = H_padded / out_h`, the same along W). For each class
//! `c ≥ 1`: the cells where `c` is the argmax (ties go to the lower class) and `p_c ≥`
//! the threshold; their 8-connected components; components of fewer than
//! [`MIN_CELLS`] cells dropped; the box `[min_col·s, min_row·s, (max_col+1−min_col)·s,
//! (max_row+1−min_row)·s]` clipped to the unpadded image; the confidence the mean `p_c`
//! over the component's cells. Detections come class by class, each class's in the
//! raster order of their first cell.

use super::{Detection, MapKind, CLASSES};

/// The output's channel count: background and the three [`CLASSES`].
pub const CHANNELS: usize = 1 + CLASSES.len();

/// The smallest component kept, cells.
pub const MIN_CELLS: usize = 4;

/// The default per-cell probability threshold.
pub const DEFAULT_THRESHOLD: f32 = 0.5;

/// The stride of an output grid of `out_h × out_w` cells over a padded input of
/// `padded_h × padded_w` pixels: the same whole number along both axes, else an error.
pub fn stride(padded_h: u32, padded_w: u32, out_h: usize, out_w: usize) -> Result<u32, String> {
    let bad = || {
        format!("model output grid {out_h}×{out_w} is not a whole-stride reduction of the {padded_h}×{padded_w} input")
    };
    if out_h == 0 || out_w == 0 {
        return Err(bad());
    }
    let (h, w) = (padded_h as usize, padded_w as usize);
    if h % out_h != 0 || w % out_w != 0 || h / out_h != w / out_w {
        return Err(bad());
    }
    u32::try_from(h / out_h).map_err(|_| bad())
}

/// One image's scores: `[CHANNELS, rows, cols]` row-major (`N = 1` of the output).
#[derive(Debug, Clone, Copy)]
pub struct Scores<'a> {
    /// Grid rows (`H/s`).
    pub rows: usize,
    /// Grid columns (`W/s`).
    pub cols: usize,
    /// `CHANNELS × rows × cols` probabilities.
    pub data: &'a [f32],
}

impl Scores<'_> {
    fn p(&self, c: usize, r: usize, q: usize) -> f32 {
        self.data[(c * self.rows + r) * self.cols + q]
    }

    /// The argmax class of a cell (ties to the lower class; NaN never wins).
    fn argmax(&self, r: usize, q: usize) -> usize {
        let mut best = 0;
        let mut best_p = self.p(0, r, q);
        for c in 1..CHANNELS {
            let p = self.p(c, r, q);
            if p > best_p || (best_p.is_nan() && !p.is_nan()) {
                best = c;
                best_p = p;
            }
        }
        best
    }
}

/// Decodes one image's scores into detections on `map`, boxes in pixels of the unpadded
/// `width × height` image.
///
/// # Errors
/// The data length is not `CHANNELS × rows × cols`.
pub fn decode(
    scores: &Scores<'_>,
    stride: u32,
    width: u32,
    height: u32,
    threshold: f32,
    map: MapKind,
) -> Result<Vec<Detection>, String> {
    let (rows, cols) = (scores.rows, scores.cols);
    if scores.data.len() != CHANNELS * rows * cols {
        return Err(format!(
            "model output has {} values, expected {CHANNELS}×{rows}×{cols}",
            scores.data.len()
        ));
    }
    let s = f64::from(stride);
    let mut out = Vec::new();
    let winners: Vec<usize> = (0..rows * cols)
        .map(|i| scores.argmax(i / cols, i % cols))
        .collect();
    for (c, label) in CLASSES.iter().enumerate().map(|(i, l)| (i + 1, l)) {
        let mut member: Vec<bool> = (0..rows * cols)
            .map(|i| winners[i] == c && scores.p(c, i / cols, i % cols) >= threshold)
            .collect();
        for start in 0..rows * cols {
            if !member[start] {
                continue;
            }
            member[start] = false;
            let mut stack = vec![start];
            let (mut r0, mut r1, mut q0, mut q1) = (rows, 0, cols, 0);
            let (mut n, mut sum) = (0usize, 0f64);
            while let Some(i) = stack.pop() {
                let (r, q) = (i / cols, i % cols);
                r0 = r0.min(r);
                r1 = r1.max(r);
                q0 = q0.min(q);
                q1 = q1.max(q);
                n += 1;
                sum += f64::from(scores.p(c, r, q));
                for dr in -1isize..=1 {
                    for dq in -1isize..=1 {
                        let (Some(rr), Some(qq)) =
                            (r.checked_add_signed(dr), q.checked_add_signed(dq))
                        else {
                            continue;
                        };
                        if rr < rows && qq < cols && member[rr * cols + qq] {
                            member[rr * cols + qq] = false;
                            stack.push(rr * cols + qq);
                        }
                    }
                }
            }
            if n < MIN_CELLS {
                continue;
            }
            let x = q0 as f64 * s;
            let y = r0 as f64 * s;
            let x1 = ((q1 + 1) as f64 * s).min(f64::from(width));
            let y1 = ((r1 + 1) as f64 * s).min(f64::from(height));
            if x1 <= x || y1 <= y {
                continue; // entirely in the padding
            }
            out.push(Detection {
                x,
                y,
                w: x1 - x,
                h: y1 - y,
                class: Some((*label).to_string()),
                confidence: Some(sum / n as f64),
                map,
            });
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A grid where every cell is background (p0 = 1) except the given (class, row, col, p)
    /// cells, whose remaining probability goes to the background.
    fn grid(rows: usize, cols: usize, cells: &[(usize, usize, usize, f32)]) -> Vec<f32> {
        let mut d = vec![0.0; CHANNELS * rows * cols];
        d[..rows * cols].fill(1.0);
        for &(c, r, q, p) in cells {
            d[(c * rows + r) * cols + q] = p;
            d[r * cols + q] = 1.0 - p;
        }
        d
    }

    fn run(rows: usize, cols: usize, d: &[f32], s: u32, w: u32, h: u32) -> Vec<Detection> {
        decode(
            &Scores {
                rows,
                cols,
                data: d,
            },
            s,
            w,
            h,
            DEFAULT_THRESHOLD,
            MapKind::Depth,
        )
        .unwrap()
    }

    #[test]
    fn stride_from_shapes() {
        assert_eq!(stride(64, 128, 8, 16), Ok(8));
        assert_eq!(stride(64, 128, 4, 8), Ok(16));
        assert!(stride(64, 128, 8, 8).is_err());
        assert!(stride(64, 128, 6, 12).is_err());
        assert!(stride(64, 128, 0, 8).is_err());
    }

    #[test]
    fn one_component_box_and_mean_confidence() {
        // rebar_exposure on cells (1,2), (1,3), (2,3), (2,2): box cols 2..3, rows 1..2.
        let d = grid(
            4,
            6,
            &[
                (3, 1, 2, 0.9),
                (3, 1, 3, 0.7),
                (3, 2, 3, 0.8),
                (3, 2, 2, 0.8),
            ],
        );
        let dets = run(4, 6, &d, 8, 48, 32);
        assert_eq!(dets.len(), 1);
        let b = &dets[0];
        assert_eq!((b.x, b.y, b.w, b.h), (16.0, 8.0, 16.0, 16.0));
        assert_eq!(b.class.as_deref(), Some("rebar_exposure"));
        assert!((b.confidence.unwrap() - 0.8).abs() < 1e-6);
        assert_eq!(b.map, MapKind::Depth);
    }

    #[test]
    fn diagonal_cells_are_connected() {
        let cells: Vec<_> = (0..4).map(|i| (1, i, i, 0.9)).collect();
        let dets = run(4, 4, &grid(4, 4, &cells), 4, 16, 16);
        assert_eq!(dets.len(), 1);
        assert_eq!(
            (dets[0].x, dets[0].y, dets[0].w, dets[0].h),
            (0.0, 0.0, 16.0, 16.0)
        );
        assert_eq!(dets[0].class.as_deref(), Some("surface_void"));
    }

    #[test]
    fn small_components_dropped_and_classes_separate() {
        // A lone void cell and a 3-cell void (both under MIN_CELLS); a misalignment run of 4
        // next to a void run of 4 (not merged).
        let mut cells = vec![
            (1, 0, 0, 0.9),
            (1, 0, 5, 0.9),
            (1, 0, 6, 0.9),
            (1, 0, 7, 0.9),
        ];
        cells.extend((0..4).map(|q| (2, 2, q, 0.6)));
        cells.extend((4..8).map(|q| (1, 2, q, 0.6)));
        let dets = run(4, 8, &grid(4, 8, &cells), 8, 64, 32);
        let got: Vec<_> = dets
            .iter()
            .map(|d| (d.class.clone().unwrap(), d.x, d.w))
            .collect();
        assert_eq!(
            got,
            vec![
                ("surface_void".to_string(), 32.0, 32.0),
                ("misalignment".to_string(), 0.0, 32.0)
            ]
        );
    }

    #[test]
    fn threshold_and_argmax() {
        // p = 0.45 (the argmax, the rest spread) is below the threshold: nothing.
        let (rows, cols) = (1, 4);
        let cells: Vec<_> = (0..cols).map(|q| (3, 0, q, 0.45)).collect();
        let mut d = grid(rows, cols, &cells);
        for q in 0..cols {
            d[q] = 0.3; // background
            d[cols + q] = 0.25; // surface_void
        }
        assert!(run(rows, cols, &d, 8, 32, 8).is_empty());
        // Exactly at the threshold: taken.
        for q in 0..cols {
            d[3 * cols + q] = 0.5;
            d[q] = 0.25;
        }
        assert_eq!(run(rows, cols, &d, 8, 32, 8).len(), 1);
        // A tie with the background goes to the background.
        d[0] = 0.5;
        d[cols] = 0.0;
        assert!(run(rows, cols, &d, 8, 32, 8).is_empty());
    }

    #[test]
    fn boxes_clipped_to_the_unpadded_image() {
        // Cells (2..3, 4..5) of a 4×6 grid at stride 8 over a 45×30 image.
        let d = grid(
            4,
            6,
            &[
                (3, 2, 4, 0.9),
                (3, 2, 5, 0.9),
                (3, 3, 4, 0.9),
                (3, 3, 5, 0.9),
            ],
        );
        let dets = run(4, 6, &d, 8, 45, 30);
        assert_eq!(dets.len(), 1);
        assert_eq!(
            (dets[0].x, dets[0].y, dets[0].w, dets[0].h),
            (32.0, 16.0, 13.0, 14.0)
        );
        // Entirely in the padding: dropped.
        let dets = run(4, 6, &d, 8, 30, 14);
        assert!(dets.is_empty());
    }

    #[test]
    fn wrong_length_is_an_error() {
        let d = vec![0.0; 10];
        assert!(decode(
            &Scores {
                rows: 2,
                cols: 2,
                data: &d
            },
            8,
            16,
            16,
            0.5,
            MapKind::Height
        )
        .is_err());
    }
}
