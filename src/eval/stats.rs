//! Success-rate intervals and the task loss.

use crate::sim::env::Action;

/// Two-sided 95 % normal quantile.
pub const Z95: f64 = 1.959_963_984_540_054;

/// Wilson score interval for `successes` out of `n` at normal quantile `z`. It stays inside
/// [0, 1] and is not degenerate at 0 or n successes, unlike the Wald interval. n = 0 gives
/// the vacuous [0, 1].
pub fn wilson(successes: usize, n: usize, z: f64) -> [f64; 2] {
    if n == 0 {
        return [0.0, 1.0];
    }
    let nf = n as f64;
    let p = successes as f64 / nf;
    let z2 = z * z;
    let denom = 1.0 + z2 / nf;
    let centre = (p + z2 / (2.0 * nf)) / denom;
    let half = z * (p * (1.0 - p) / nf + z2 / (4.0 * nf * nf)).sqrt() / denom;
    // At 0 and n successes the bounds are exactly 0 and 1; rounding would leave ~1e-17.
    let lo = if successes == 0 {
        0.0
    } else {
        (centre - half).max(0.0)
    };
    let hi = if successes >= n {
        1.0
    } else {
        (centre + half).min(1.0)
    };
    [lo, hi]
}

/// Mean absolute difference over every dimension of every action (the paper's task loss for
/// one plan), in the simulator's action units; None when the lengths differ or are zero.
pub fn task_loss(planned: &[Action], truth: &[Action]) -> Option<f64> {
    if planned.len() != truth.len() || planned.is_empty() {
        return None;
    }
    let mut sum = 0.0f64;
    for (p, t) in planned.iter().zip(truth) {
        for (a, b) in p.iter().zip(t) {
            sum += f64::from((a - b).abs());
        }
    }
    Some(sum / (planned.len() * planned[0].len()) as f64)
}
