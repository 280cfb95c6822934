//! Parsers of the numeric flags every `incise` command shares (the nodes, the benches, replay), so that no value can hang or
//! panic a node: each is checked when the command line is read (`--rate 0` once spun a loop at
//! 100 % CPU, `--rate nan` divided by zero), in the style of the scene keys' errors.

/// Longest run a `--duration` may ask for, s (11.6 days).
pub const MAX_SECONDS: f64 = 1e6;

fn number(s: &str) -> Result<f64, String> {
    s.trim()
        .parse::<f64>()
        .map_err(|_| format!("`{s}`: expected a number"))
}

/// A value that must be a finite number (`--threshold`, `--min`): `nan` or `inf` would match
/// no voxel, or all, silently.
pub fn finite(s: &str) -> Result<f64, String> {
    let v = number(s)?;
    if v.is_finite() {
        Ok(v)
    } else {
        Err(format!("{v}: expected a finite number"))
    }
}

/// A replay's `--rate`: a speed factor, 0.01 to 100 (1 = as recorded).
pub fn speed(s: &str) -> Result<f64, String> {
    let v = number(s)?;
    if v.is_finite() && (0.01..=100.0).contains(&v) {
        Ok(v)
    } else {
        Err(format!(
            "{v}: expected a speed of 0.01 to 100 (1 = as recorded)"
        ))
    }
}

/// A parser of a finite value in [lo, hi] `unit`, for `value_parser = within(…)`.
pub fn within(
    lo: f64,
    hi: f64,
    unit: &'static str,
) -> impl Fn(&str) -> Result<f64, String> + Clone + Send + Sync + 'static {
    move |s| in_range(s, lo, false, hi, unit)
}

/// A parser of a finite value in (lo, hi] `unit` (a period, a speed, a limit: > 0).
pub fn above(
    lo: f64,
    hi: f64,
    unit: &'static str,
) -> impl Fn(&str) -> Result<f64, String> + Clone + Send + Sync + 'static {
    move |s| in_range(s, lo, true, hi, unit)
}

fn in_range(s: &str, lo: f64, lo_open: bool, hi: f64, unit: &str) -> Result<f64, String> {
    let v = number(s)?;
    let low_ok = if lo_open { v > lo } else { v >= lo };
    if v.is_finite() && low_ok && v <= hi {
        Ok(v)
    } else if lo_open {
        Err(format!(
            "{v}: expected more than {lo} and at most {hi} {unit}"
        ))
    } else {
        Err(format!("{v}: expected {lo} to {hi} {unit}"))
    }
}

/// `--duration`: finite seconds, 0 to [`MAX_SECONDS`].
pub fn seconds(s: &str) -> Result<f64, String> {
    in_range(s, 0.0, false, MAX_SECONDS, "s")
}

/// A loop's `--rate`: 1 to 10,000 periods per second (what the RT ticker can keep).
pub fn rate_hz(s: &str) -> Result<f64, String> {
    in_range(s, 1.0, false, 10_000.0, "Hz")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bad_numbers_are_refused_with_the_range() {
        for bad in ["0", "-5", "nan", "inf", "1e9", "x"] {
            let e = rate_hz(bad).unwrap_err();
            assert!(e.contains("expected"), "{bad}: {e}");
        }
        assert_eq!(rate_hz("1000"), Ok(1000.0));
        for bad in ["-1", "nan", "inf", "1e12"] {
            assert!(seconds(bad).unwrap_err().contains("0 to"), "{bad}");
        }
        assert_eq!(seconds("0"), Ok(0.0));
        assert!(speed("0").is_err() && speed("nan").is_err());
        assert_eq!(speed("0.5"), Ok(0.5));
        let hz = within(0.0, 1000.0, "Hz");
        assert_eq!(hz("0"), Ok(0.0));
        assert_eq!(hz("nan").unwrap_err(), "NaN: expected 0 to 1000 Hz");
        let dt = above(0.0, 1.0, "s");
        assert!(dt("0").unwrap_err().contains("more than 0 and at most 1 s"));
        assert_eq!(dt("0.025"), Ok(0.025));
    }
}
