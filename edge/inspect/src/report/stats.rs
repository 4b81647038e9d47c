//! Exact per-group statistics of signed deviations.
//!
//! Percentiles use the nearest-rank definition: the p-th percentile of `n` values is the
//! `ceil(p n / 100)`-th smallest (1-based), so at least p % of the values are ≤ it. It is
//! computed exactly with `select_nth_unstable` (O(n)) on the group's own buffer.

/// The nearest-rank `pct` percentile (0 < pct ≤ 100) of `values` (reordered in place);
/// 0 for an empty slice.
pub fn percentile(values: &mut [f64], pct: u32) -> f64 {
    if values.is_empty() {
        return 0.0;
    }
    let n = values.len() as u64;
    let rank = (u64::from(pct.clamp(1, 100)) * n).div_ceil(100).max(1);
    let (_, v, _) = values.select_nth_unstable_by((rank - 1) as usize, |a, b| a.total_cmp(b));
    *v
}

/// The median of `values` (reordered in place): the middle value, or the mean of the two
/// middle values for an even count; 0 for an empty slice.
pub fn median(values: &mut [f64]) -> f64 {
    let n = values.len();
    if n == 0 {
        return 0.0;
    }
    let (lo, hi, _) = values.select_nth_unstable_by(n / 2, |a, b| a.total_cmp(b));
    let hi = *hi;
    if n % 2 == 1 {
        hi
    } else {
        let lo = lo.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        0.5 * (lo + hi)
    }
}

/// Statistics of one group of signed deviations, metres.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub(crate) struct GroupStats {
    pub n: u64,
    pub sum_signed: f64,
    pub sum_abs: f64,
    pub max_abs: f64,
    /// Signed value of largest magnitude (the first one met on ties).
    pub peak_signed: f64,
    pub p95_signed: f64,
    pub p95_abs: f64,
    /// Values with `|v| <= tol`.
    pub within_tol: u64,
    /// Values with `|v| <= threshold`.
    pub within_threshold: u64,
}

/// Statistics of `values` (overwritten: they end as absolute values, reordered).
pub(crate) fn group_stats(values: &mut [f64], tol: f64, threshold: f64) -> GroupStats {
    let mut s = GroupStats {
        n: values.len() as u64,
        ..GroupStats::default()
    };
    for &v in values.iter() {
        let a = v.abs();
        s.sum_signed += v;
        s.sum_abs += a;
        if a > s.max_abs {
            s.max_abs = a;
            s.peak_signed = v;
        }
        s.within_tol += u64::from(a <= tol);
        s.within_threshold += u64::from(a <= threshold);
    }
    s.p95_signed = percentile(values, 95);
    for v in values.iter_mut() {
        *v = v.abs();
    }
    s.p95_abs = percentile(values, 95);
    s
}
