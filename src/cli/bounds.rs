//! Value parsers for numeric arguments. Each number is parsed as a signed (or real) value, so
//! `--steps -1` is refused with the reason rather than read as an unknown flag, and checked
//! against bounds: every argument that scales memory or time has an upper one. The arguments
//! using them also set `allow_negative_numbers`, so clap hands `-1` to the parser.

/// Counts: an integer in `min..=max`.
pub fn count(min: usize, max: usize) -> impl Fn(&str) -> Result<usize, String> + Clone {
    move |s: &str| {
        let v = whole(s)?;
        if v < min as i128 {
            return Err(format!("must be at least {min}, got {v}"));
        }
        if v > max as i128 {
            return Err(format!(
                "must be at most {max} (it scales memory or time), got {v}"
            ));
        }
        Ok(v as usize)
    }
}

/// Seeds: any integer from 0 to u64::MAX.
pub fn seed(s: &str) -> Result<u64, String> {
    let v = whole(s)?;
    u64::try_from(v)
        .map_err(|_| format!("a seed is a whole number from 0 to {}, got {v}", u64::MAX))
}

/// Any integer, wide enough that negative and huge values reach the bound checks.
fn whole(s: &str) -> Result<i128, String> {
    s.trim()
        .parse()
        .map_err(|_| format!("{s:?} is not a whole number"))
}

/// Real values: finite and in `min..=max`.
pub fn real(min: f64, max: f64) -> impl Fn(&str) -> Result<f64, String> + Clone {
    move |s: &str| {
        let v: f64 = s
            .trim()
            .parse()
            .map_err(|_| format!("{s:?} is not a number"))?;
        if !v.is_finite() {
            return Err(format!("must be finite, got {v}"));
        }
        if v < min || v > max {
            return Err(format!("must be in {min}..={max}, got {v}"));
        }
        Ok(v)
    }
}

/// As [`real`], for f32 arguments.
pub fn real32(min: f64, max: f64) -> impl Fn(&str) -> Result<f32, String> + Clone {
    let inner = real(min, max);
    move |s: &str| inner(s).map(|v| v as f32)
}

/// Upper bounds shared by several commands.
pub const MAX_EPISODES: usize = 100_000;
pub const MAX_STEPS: usize = 1000;
pub const MAX_BATCH: usize = 256;
pub const MAX_SAMPLES: usize = 64;
pub const MAX_GUIDANCE: f64 = 100.0;
pub const MAX_RUNS: usize = 10_000;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn negative_and_huge_values_get_their_reason() {
        let steps = count(1, MAX_STEPS);
        assert_eq!(steps("20"), Ok(20));
        assert!(steps("-1").unwrap_err().contains("at least 1, got -1"));
        assert!(steps("1000000").unwrap_err().contains("at most 1000"));
        assert!(steps("x").unwrap_err().contains("not a whole number"));
        assert_eq!(seed("18446744073709551615"), Ok(u64::MAX));
        assert!(seed("-3").unwrap_err().contains("from 0"));
        let g = real(0.0, MAX_GUIDANCE);
        assert_eq!(g("1.5"), Ok(1.5));
        assert!(g("-1").unwrap_err().contains("in 0..=100"));
        assert!(g("nan").unwrap_err().contains("finite"));
        assert!(g("inf").unwrap_err().contains("finite"));
    }
}
