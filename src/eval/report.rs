//! Result rows (one per variant and task, plus an "all" row per variant), their JSON lines and
//! the human table laid out like the paper's Table 2 (variants down, tasks across).

use serde::Serialize;

use super::episodes::EpisodeResult;
use super::stats::{clustered_rate_ci, wilson, Z95};
use super::variant::Variant;

/// Task name of the pooled row.
pub const ALL: &str = "all";

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Row {
    pub variant: String,
    pub task: String,
    pub episodes: usize,
    pub successes: usize,
    pub success_rate: f64,
    /// 95 % Wilson interval of the success rate.
    pub ci95: [f64; 2],
    pub mean_reward: f64,
    /// Mean over plans of the mean |IDM action - oracle action| (simulator units); None when
    /// no plan had an oracle counterpart.
    pub task_loss: Option<f64>,
    /// Plans made (pick-and-place steps taken).
    pub plans: usize,
    /// Of the steps that began with an open goal: the share whose first grasp took an object
    /// an open goal moves (right object), and the share that grasped anything. None without
    /// such steps.
    pub right_pick_rate: Option<f64>,
    /// 95 % interval of `right_pick_rate` with episodes as the independent units
    /// ([`clustered_rate_ci`]): an episode's steps share its scene.
    pub right_pick_ci95: Option<[f64; 2]>,
    pub pick_rate: Option<f64>,
    /// Goal objects the episodes moved and let go, and the median and 90th percentile of
    /// their placement errors (mm from the goal's reference point: bowl centre, container
    /// centre or target pose). None without placements (or in journals from before).
    pub placed: usize,
    pub placement_mm_median: Option<f64>,
    pub placement_mm_p90: Option<f64>,
    /// Medians over steps of the executed pick-and-place's distance from the oracle's
    /// ([`StepError`](super::episodes::StepError)): pick and place xy (mm) and turn (degrees),
    /// and the 90th percentile of the pick's. For oracle-video the action decoding's error.
    pub vs_oracle_steps: usize,
    pub pick_vs_oracle_mm_median: Option<f64>,
    pub pick_vs_oracle_mm_p90: Option<f64>,
    pub place_vs_oracle_mm_median: Option<f64>,
    pub turn_vs_oracle_deg_median: Option<f64>,
}

impl Row {
    pub fn new(variant: Variant, task: &str, results: &[EpisodeResult]) -> Row {
        let n = results.len();
        let successes = results.iter().filter(|r| r.success).count();
        let reward: f64 = results.iter().map(|r| f64::from(r.reward)).sum();
        let loss_steps: usize = results.iter().map(|r| r.loss_steps).sum();
        let loss_sum: f64 = results.iter().map(|r| r.loss_sum).sum();
        let placements: Vec<f64> = results
            .iter()
            .flat_map(|r| r.placement_mm.iter().flatten())
            .map(|&mm| f64::from(mm))
            .collect();
        let errors: Vec<_> = results
            .iter()
            .flat_map(|r| r.vs_oracle.iter().flatten())
            .collect();
        let of = |f: fn(&super::episodes::StepError) -> f32| -> Vec<f64> {
            errors.iter().map(|e| f64::from(f(e))).collect()
        };
        let (picks, places, turns) = (of(|e| e.pick_mm), of(|e| e.place_mm), of(|e| e.turn_deg));
        Row {
            variant: variant.name().to_string(),
            task: task.to_string(),
            episodes: n,
            successes,
            success_rate: if n == 0 {
                0.0
            } else {
                successes as f64 / n as f64
            },
            ci95: wilson(successes, n, Z95),
            mean_reward: if n == 0 { 0.0 } else { reward / n as f64 },
            task_loss: (loss_steps > 0).then(|| loss_sum / loss_steps as f64),
            plans: results.iter().map(|r| r.steps).sum(),
            right_pick_rate: rate(results, |r| r.right_picks),
            right_pick_ci95: clustered_rate_ci(
                &results
                    .iter()
                    .map(|r| (r.right_picks, r.pick_steps))
                    .collect::<Vec<_>>(),
                Z95,
            ),
            pick_rate: rate(results, |r| r.picks),
            placed: placements.len(),
            placement_mm_median: quantile(&placements, 0.5),
            placement_mm_p90: quantile(&placements, 0.9),
            vs_oracle_steps: errors.len(),
            pick_vs_oracle_mm_median: quantile(&picks, 0.5),
            pick_vs_oracle_mm_p90: quantile(&picks, 0.9),
            place_vs_oracle_mm_median: quantile(&places, 0.5),
            turn_vs_oracle_deg_median: quantile(&turns, 0.5),
        }
    }
}

/// Linear-interpolation quantile (numpy's default) of `values`; None when empty.
pub fn quantile(values: &[f64], q: f64) -> Option<f64> {
    let mut v: Vec<f64> = values.to_vec();
    v.sort_by(f64::total_cmp);
    let last = v.len().checked_sub(1)?;
    let pos = q.clamp(0.0, 1.0) * last as f64;
    let (lo, hi) = (pos.floor() as usize, pos.ceil() as usize);
    Some(v[lo] + (v[hi] - v[lo]) * (pos - lo as f64))
}

fn rate(results: &[EpisodeResult], count: fn(&EpisodeResult) -> usize) -> Option<f64> {
    let steps: usize = results.iter().map(|r| r.pick_steps).sum();
    (steps > 0).then(|| results.iter().map(count).sum::<usize>() as f64 / steps as f64)
}

/// The paper's short names of the held-out tasks.
pub fn short_task(name: &str) -> &str {
    match name {
        "put-block-in-bowl-seen-colors" => "Place Bowl",
        "packing-unseen-objects-group" => "Pack Object",
        "packing-boxes-pairs-unseen-colors" => "Pack Pair",
        other => other,
    }
}

fn cell<'a>(rows: &'a [Row], variant: &str, task: &str) -> Option<&'a Row> {
    rows.iter().find(|r| r.variant == variant && r.task == task)
}

/// Four blocks (success rate with CI, mean reward, task loss, grasp rates), variants down,
/// tasks across.
pub fn table(rows: &[Row]) -> String {
    let mut variants: Vec<&str> = Vec::new();
    let mut tasks: Vec<&str> = Vec::new();
    for r in rows {
        if !variants.contains(&r.variant.as_str()) {
            variants.push(&r.variant);
        }
        if !tasks.contains(&r.task.as_str()) {
            tasks.push(&r.task);
        }
    }
    // Columns as wide as the block's widest cell (at least the task names' 12).
    let block = |title: &str, f: &dyn Fn(&Row) -> String| {
        let cells: Vec<Vec<String>> = variants
            .iter()
            .map(|v| {
                tasks
                    .iter()
                    .map(|t| cell(rows, v, t).map(f).unwrap_or_else(|| "-".into()))
                    .collect()
            })
            .collect();
        let width = cells
            .iter()
            .flatten()
            .map(String::len)
            .max()
            .unwrap_or(0)
            .max(12);
        let mut s = format!("{title}\n{:<12}", "variant");
        for t in &tasks {
            s += &format!(" {:>width$}", short_task(t));
        }
        s += "\n";
        for (v, row) in variants.iter().zip(&cells) {
            s += &format!("{v:<12}");
            for c in row {
                s += &format!(" {c:>width$}");
            }
            s += "\n";
        }
        s
    };
    let episodes = rows
        .iter()
        .filter(|r| r.task != ALL)
        .map(|r| r.episodes)
        .max()
        .unwrap_or(0);
    let mut out = block(
        &format!("success rate % [95% Wilson CI], {episodes} episodes per task"),
        &|r| {
            format!(
                "{:.1} [{:.1}, {:.1}]",
                100.0 * r.success_rate,
                100.0 * r.ci95[0],
                100.0 * r.ci95[1]
            )
        },
    );
    out += "\n";
    out += &block("mean reward", &|r| format!("{:.3}", r.mean_reward));
    out += "\n";
    out += &block(
        "task loss (mean L1, IDM actions vs oracle, simulator units)",
        &|r| r.task_loss.map_or("-".into(), |l| format!("{l:.4}")),
    );
    out += "\n";
    out += &block(
        "steps picking an object the goal moves % [95% CI, episodes as units] (picking any \
         object %)",
        &|r| match (r.right_pick_rate, r.right_pick_ci95, r.pick_rate) {
            (Some(right), Some(ci), Some(any)) => format!(
                "{:.1} [{:.1}, {:.1}] ({:.1})",
                100.0 * right,
                100.0 * ci[0],
                100.0 * ci[1],
                100.0 * any
            ),
            _ => "-".into(),
        },
    );
    out += "\n";
    out += &block(
        "placement error of moved goal objects, mm: median / p90 (objects)",
        &|r| match (r.placement_mm_median, r.placement_mm_p90) {
            (Some(m), Some(p)) => format!("{m:.0} / {p:.0} ({})", r.placed),
            _ => "-".into(),
        },
    );
    out += "\n";
    out += &block(
        "executed pick-and-place vs the oracle's from the same state: pick mm median (p90) / \
         place mm median / turn deg median (steps)",
        &|r| match (
            r.pick_vs_oracle_mm_median,
            r.pick_vs_oracle_mm_p90,
            r.place_vs_oracle_mm_median,
            r.turn_vs_oracle_deg_median,
        ) {
            (Some(pick), Some(p90), Some(place), Some(turn)) => format!(
                "{pick:.1} ({p90:.1}) / {place:.1} / {turn:.1} ({})",
                r.vs_oracle_steps
            ),
            _ => "-".into(),
        },
    );
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn journal_lines_from_before_pick_counts_drop_out_of_the_pick_rates() {
        let old: EpisodeResult = serde_json::from_str(
            r#"{"seed":1,"steps":2,"reward":0.0,"success":false,"loss_sum":0.2,"loss_steps":2}"#,
        )
        .unwrap();
        assert_eq!((old.pick_steps, old.picks, old.right_picks), (0, 0, 0));
        let new = EpisodeResult {
            seed: 2,
            pick_steps: 4,
            picks: 3,
            right_picks: 1,
            ..old.clone()
        };
        let row = Row::new(Variant::GtAr, "t", &[old.clone(), new]);
        assert_eq!(row.right_pick_rate, Some(0.25));
        assert_eq!(row.pick_rate, Some(0.75));
        assert_eq!(Row::new(Variant::GtAr, "t", &[old]).pick_rate, None);
        // One episode with steps: no spread between episodes, so Wilson's 1 of 4.
        let [lo, hi] = wilson(1, 4, Z95);
        let want = format!("25.0 [{:.1}, {:.1}] (75.0)", 100.0 * lo, 100.0 * hi);
        assert!(table(&[row]).contains(&want), "{want}");
    }
}
