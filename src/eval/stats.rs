//! Success-rate intervals, the episode-clustered interval of the grasp rates, and the task
//! loss.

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
    wilson_rate(successes as f64 / n as f64, n as f64, z)
}

/// 95 %-style interval of a rate pooled over episodes, sum(events) / sum(trials), where the
/// trials of one episode are not independent (the replanning steps of one scene share its
/// layout and the planner's habits there). Episodes are the independent units: the ratio's
/// variance is the linearised (cluster-robust) one, with the small-sample factor n / (n - 1),
/// and it sets an effective number of trials, p (1 - p) / variance, capped at the real count,
/// for a Wilson interval (the effective-sample-size Wilson interval of survey statistics).
/// At a pooled rate of 0 or 1 the variance says nothing, and the plain Wilson interval on all
/// trials is used. Input: (events, trials) per episode. None without trials.
pub fn clustered_rate_ci(per_episode: &[(usize, usize)], z: f64) -> Option<[f64; 2]> {
    let events: usize = per_episode.iter().map(|e| e.0).sum();
    let trials: usize = per_episode.iter().map(|e| e.1).sum();
    if trials == 0 {
        return None;
    }
    let p = events as f64 / trials as f64;
    let clusters = per_episode.iter().filter(|e| e.1 > 0).count();
    let total = trials as f64;
    let residuals: f64 = per_episode
        .iter()
        .map(|&(y, m)| (y as f64 - p * m as f64).powi(2))
        .sum();
    let variance = if clusters > 1 {
        clusters as f64 / (clusters - 1) as f64 * residuals / (total * total)
    } else {
        0.0
    };
    let binomial = p * (1.0 - p);
    let effective = if binomial > 0.0 && variance > 0.0 {
        (binomial / variance).min(total)
    } else {
        total
    };
    Some(wilson_rate(p, effective, z))
}

/// Wilson score interval for an observed rate `p` over a possibly fractional number of trials.
/// At p = 0 and 1 the bounds are exactly 0 and 1; rounding would leave ~1e-17.
fn wilson_rate(p: f64, n: f64, z: f64) -> [f64; 2] {
    let z2 = z * z;
    let denom = 1.0 + z2 / n;
    let centre = (p + z2 / (2.0 * n)) / denom;
    let half = z * (p * (1.0 - p) / n + z2 / (4.0 * n * n)).sqrt() / denom;
    let lo = if p <= 0.0 {
        0.0
    } else {
        (centre - half).max(0.0)
    };
    let hi = if p >= 1.0 {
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
