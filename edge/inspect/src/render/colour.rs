//! The deviation colour scale (DESIGN §7): by |deviation| against the threshold `T`:
//! `≤ T` green, `≤ 2T` yellow, from `2T` to `4T` a ramp yellow → orange → red, `≥ 4T` red.
//! The sign is not coloured (a depression and a protrusion of the same size look the same);
//! labels carry it (`-` depression, `+` protrusion), so the picture stays legible for the
//! colour-blind-safe reading "green is fine, warm is not".

use super::canvas::Rgb;

/// Within tolerance.
pub(crate) const GREEN: Rgb = [40, 160, 70];
/// Up to twice the tolerance.
pub(crate) const YELLOW: Rgb = [245, 205, 0];
/// Middle of the 2T..4T ramp.
pub(crate) const ORANGE: Rgb = [245, 130, 0];
/// Four times the tolerance or more.
pub(crate) const RED: Rgb = [210, 25, 25];
/// Points attributed to no element (clutter) when a design model is present.
pub(crate) const CLUTTER: Rgb = [175, 175, 175];

/// The colour for an absolute deviation `abs_m` under threshold `t_m` (both metres, `t_m > 0`).
/// Non-finite deviations get the clutter grey.
pub(crate) fn deviation_colour(abs_m: f64, t_m: f64) -> Rgb {
    if !abs_m.is_finite() {
        return CLUTTER;
    }
    let a = abs_m.abs();
    if a <= t_m {
        GREEN
    } else if a <= 2.0 * t_m {
        YELLOW
    } else if a >= 4.0 * t_m {
        RED
    } else {
        ramp((a - 2.0 * t_m) / (2.0 * t_m))
    }
}

/// Yellow at 0, orange at 0.5, red at 1 (clamped).
pub(crate) fn ramp(f: f64) -> Rgb {
    let f = f.clamp(0.0, 1.0);
    if f <= 0.5 {
        mix(YELLOW, ORANGE, f * 2.0)
    } else {
        mix(ORANGE, RED, (f - 0.5) * 2.0)
    }
}

/// `a` + (`b` - `a`) · `f`, per channel, rounded.
pub(crate) fn mix(a: Rgb, b: Rgb, f: f64) -> Rgb {
    let c = |i: usize| (a[i] as f64 + (b[i] as f64 - a[i] as f64) * f).round() as u8;
    [c(0), c(1), c(2)]
}
