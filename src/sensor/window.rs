//! The exposure window against the PSD stream: the one rule the CLI, the simulator's round trip
//! and the service apply (through [`resolve_window`]).
//!
//! A sample stands for the interval up to the next one, and the software that writes a stream
//! rounds its timestamps (29,999 / 15,000 s is written 1.999933). So a window that starts before
//! the first sample or ends after the last one by at most a tolerance is accepted, clamped to
//! the stream, and reported as a warning naming the end and by how much. The tolerance is
//! [`DEFAULT_TOLERANCE_PERIODS`] of the stream's median sample spacing unless a capture or a
//! setting gives one in seconds. Beyond it the error names the field, the end of the stream it
//! passes, by how many seconds and samples, and the stream's range.

use crate::{Error, Result};

/// The default tolerance, in sample periods (the stream's median spacing): one period for the
/// interval the last sample stands for, a half for timestamps rounded when they were written.
pub const DEFAULT_TOLERANCE_PERIODS: f64 = 1.5;

/// A window checked against a stream.
#[derive(Debug, Clone, PartialEq)]
pub struct ResolvedWindow {
    /// The window, clamped to the stream's first and last samples.
    pub window: [f64; 2],
    /// The tolerance applied, in seconds.
    pub tolerance_s: f64,
    /// One line per clamped end: which end, by how much.
    pub warnings: Vec<String>,
}

/// The median spacing of strictly increasing times (0 for fewer than two).
pub fn median_period(t: &[f64]) -> f64 {
    let mut d: Vec<f64> = t.windows(2).map(|w| w[1] - w[0]).collect();
    if d.is_empty() {
        return 0.0;
    }
    let mid = d.len() / 2;
    let (_, m, _) = d.select_nth_unstable_by(mid, f64::total_cmp);
    *m
}

/// Checks that a tolerance given in seconds can be used: finite and not negative.
pub fn check_tolerance(v: f64) -> std::result::Result<f64, String> {
    if v.is_finite() && v >= 0.0 {
        Ok(v)
    } else {
        Err(format!(
            "the window tolerance must be a finite number of seconds >= 0, not {v}"
        ))
    }
}

/// Seconds as a short decimal (at most nine places, trailing zeros dropped).
pub fn seconds(v: f64) -> String {
    let s = format!("{v:.9}");
    let s = s.trim_end_matches('0').trim_end_matches('.');
    if s == "-0" {
        "0".into()
    } else {
        s.to_string()
    }
}

/// Resolves the exposure window `[start, end]` (a bound not given is the stream's end) against
/// the stream's times `t` (at least two, strictly increasing). `tolerance_s` overrides the
/// default of [`DEFAULT_TOLERANCE_PERIODS`] median sample periods. Errors are
/// [`Error::Input`] from `source` at the field that is wrong (`exposure_start_s` or
/// `exposure_end_s`).
pub fn resolve_window(
    t: &[f64],
    start: Option<f64>,
    end: Option<f64>,
    tolerance_s: Option<f64>,
    source: &str,
) -> Result<ResolvedWindow> {
    assert!(t.len() >= 2, "a stream has at least two samples");
    let (first, last) = (t[0], t[t.len() - 1]);
    let period = median_period(t);
    let tolerance = tolerance_s.unwrap_or(DEFAULT_TOLERANCE_PERIODS * period);
    // Differences below this are rounding of the same instant: no warning.
    let exact = 1e-9 * (last - first).abs().max(1.0);
    let range = format!("[{}, {}] s", seconds(first), seconds(last));
    let tol_text = match tolerance_s {
        Some(v) => format!("tolerance {} s", seconds(v)),
        None => format!(
            "tolerance {} s = {DEFAULT_TOLERANCE_PERIODS} sample periods of {} s",
            seconds(tolerance),
            seconds(period)
        ),
    };
    let samples = |d: f64| {
        if period > 0.0 {
            format!("{:.2}", d / period)
        } else {
            "?".into()
        }
    };
    let mut warnings = Vec::new();
    let mut clamp = |field: &str, v: f64| -> Result<f64> {
        if !v.is_finite() {
            return Err(Error::input(source, field, format!("{v} is not finite")));
        }
        let (side, anchor, by) = if v < first {
            ("before the stream's first sample", first, first - v)
        } else if v > last {
            ("after the stream's last sample", last, v - last)
        } else {
            return Ok(v);
        };
        if by <= exact {
            return Ok(anchor);
        }
        if by > tolerance + exact {
            return Err(Error::input(
                source,
                field,
                format!(
                    "{field} = {} s is outside the stream: {} s ({} samples) {side} at {} s; the stream covers {range} ({tol_text})",
                    seconds(v),
                    seconds(by),
                    samples(by),
                    seconds(anchor),
                ),
            ));
        }
        warnings.push(format!(
            "{field} = {} s is {} s ({} samples) {side} at {} s, within the {tol_text}: the window is clamped to {} s",
            seconds(v),
            seconds(by),
            samples(by),
            seconds(anchor),
            seconds(anchor),
        ));
        Ok(anchor)
    };
    let s = clamp("exposure_start_s", start.unwrap_or(first))?;
    let e = clamp("exposure_end_s", end.unwrap_or(last))?;
    let (given_s, given_e) = (start.unwrap_or(first), end.unwrap_or(last));
    if given_s >= given_e {
        return Err(Error::input(
            source,
            "exposure_end_s",
            format!(
                "the exposure window [{}, {}] s is empty: exposure_end_s must be after exposure_start_s",
                seconds(given_s),
                seconds(given_e)
            ),
        ));
    }
    if s >= e {
        return Err(Error::input(
            source,
            "exposure_end_s",
            format!(
                "the exposure window [{}, {}] s overlaps no interval of the stream {range}: clamped to it, nothing is left",
                seconds(given_s),
                seconds(given_e)
            ),
        ));
    }
    Ok(ResolvedWindow {
        window: [s, e],
        tolerance_s: tolerance,
        warnings,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// 30,000 samples at 15 kHz from t = 0, written with six decimals as a logger does.
    fn logger_times() -> Vec<f64> {
        (0..30_000)
            .map(|j| (j as f64 / 15_000.0 * 1e6).round() / 1e6)
            .collect()
    }

    #[test]
    fn a_window_overhanging_by_one_sample_is_clamped_with_a_warning() {
        let t = logger_times();
        assert_eq!(t[t.len() - 1], 1.999933);
        let r = resolve_window(&t, Some(0.0), Some(2.0), None, "capture.json").unwrap();
        assert_eq!(r.window, [0.0, 1.999933]);
        // The median spacing of the rounded times is 0.000067 s.
        assert!(
            (r.tolerance_s - 1.5 * 0.000067).abs() < 1e-12,
            "{}",
            r.tolerance_s
        );
        assert_eq!(r.warnings.len(), 1, "{:?}", r.warnings);
        let w = &r.warnings[0];
        assert!(
            w.contains("exposure_end_s")
                && w.contains("after the stream's last sample")
                && w.contains("0.000067 s")
                && w.contains("1.00 samples"),
            "{w}"
        );
        // The start overhanging by 1.4 sample periods is clamped too.
        let r = resolve_window(&t, Some(-1.4 / 15_000.0), None, None, "c").unwrap();
        assert_eq!(r.window, [0.0, 1.999933]);
        assert!(r.warnings[0].contains("before the stream's first sample"));
        // Inside the stream: nothing to say.
        let r = resolve_window(&t, Some(0.5), Some(1.5), None, "c").unwrap();
        assert_eq!((r.window, r.warnings.len()), ([0.5, 1.5], 0));
    }

    #[test]
    fn beyond_the_tolerance_the_error_names_the_end_the_distance_and_the_range() {
        let t = logger_times();
        let e = resolve_window(&t, Some(0.0), Some(2.5), None, "capture.json").unwrap_err();
        let Error::Input {
            source_name,
            location,
            message,
        } = e
        else {
            panic!("not an input error")
        };
        assert_eq!(
            (source_name.as_str(), location.as_str()),
            ("capture.json", "exposure_end_s")
        );
        for part in [
            "outside the stream",
            "0.500067 s",
            "7463.69 samples",
            "after the stream's last sample at 1.999933 s",
            "[0, 1.999933] s",
        ] {
            assert!(message.contains(part), "'{part}' not in: {message}");
        }
        let e = resolve_window(&t, Some(-0.01), None, None, "c").unwrap_err();
        let msg = e.to_string();
        assert!(
            msg.contains("exposure_start_s") && msg.contains("before the stream's first sample"),
            "{msg}"
        );
        // Two sample periods over is refused by default, accepted with a larger tolerance.
        let two = 1.999933 + 2.0 / 15_000.0;
        assert!(resolve_window(&t, None, Some(two), None, "c").is_err());
        let r = resolve_window(&t, None, Some(two), Some(0.001), "c").unwrap();
        assert_eq!(r.window[1], 1.999933);
        assert!(
            r.warnings[0].contains("tolerance 0.001 s"),
            "{:?}",
            r.warnings
        );
        // A zero tolerance is exact.
        assert!(resolve_window(&t, None, Some(2.0), Some(0.0), "c").is_err());
    }

    #[test]
    fn empty_windows_are_refused_as_empty() {
        let t = logger_times();
        let msg = resolve_window(&t, Some(1.0), Some(1.0), None, "c")
            .unwrap_err()
            .to_string();
        assert!(msg.contains("is empty"), "{msg}");
        // Both ends within the tolerance after the last sample: nothing of the stream is left.
        let last = 1.999933;
        let msg = resolve_window(
            &t,
            Some(last + 0.2 / 15_000.0),
            Some(last + 1.0 / 15_000.0),
            None,
            "c",
        )
        .unwrap_err()
        .to_string();
        assert!(msg.contains("nothing is left"), "{msg}");
    }

    #[test]
    fn the_median_period_ignores_a_gap() {
        let mut t: Vec<f64> = (0..100).map(|j| j as f64 * 0.01).collect();
        for v in &mut t[50..] {
            *v += 0.5;
        }
        assert!((median_period(&t) - 0.01).abs() < 1e-12);
        assert_eq!(seconds(1.0 / 3.0), "0.333333333");
        assert_eq!(seconds(2.0), "2");
        assert!(check_tolerance(-1.0).is_err() && check_tolerance(f64::NAN).is_err());
    }
}
