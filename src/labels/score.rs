//! Agreement with ground-truth masks, per episode and averaged per task family.

use serde::Serialize;
use std::collections::BTreeMap;

#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Agreement {
    pub iou: f64,
    pub precision: f64,
    pub recall: f64,
}

/// IoU, precision and recall of `pred` against `gt` (nonzero = in). Both empty counts as perfect;
/// an empty prediction has precision 1 (it claims nothing wrong) and recall 0.
pub fn agreement(pred: &[u8], gt: &[u8]) -> Agreement {
    let (mut tp, mut fp, mut fnn) = (0f64, 0f64, 0f64);
    for (&p, &g) in pred.iter().zip(gt) {
        match (p != 0, g != 0) {
            (true, true) => tp += 1.0,
            (true, false) => fp += 1.0,
            (false, true) => fnn += 1.0,
            _ => {}
        }
    }
    let ratio = |a: f64, b: f64| if b == 0.0 { 1.0 } else { a / b };
    Agreement {
        iou: ratio(tp, tp + fp + fnn),
        precision: ratio(tp, tp + fp),
        recall: ratio(tp, tp + fnn),
    }
}

#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct FamilyScore {
    pub family: String,
    pub iou: f64,
    pub precision: f64,
    pub recall: f64,
    pub episodes: usize,
}

#[derive(Debug, Default)]
pub struct Scoreboard {
    per: BTreeMap<String, Vec<Agreement>>,
}

impl Scoreboard {
    pub fn add(&mut self, family: &str, a: Agreement) {
        self.per.entry(family.to_string()).or_default().push(a);
    }

    /// Means per family (sorted), then "all" over every episode.
    pub fn summary(&self) -> Vec<FamilyScore> {
        let mean = |name: &str, v: &[Agreement]| {
            let n = v.len().max(1) as f64;
            FamilyScore {
                family: name.to_string(),
                iou: v.iter().map(|a| a.iou).sum::<f64>() / n,
                precision: v.iter().map(|a| a.precision).sum::<f64>() / n,
                recall: v.iter().map(|a| a.recall).sum::<f64>() / n,
                episodes: v.len(),
            }
        };
        let mut out: Vec<FamilyScore> = self.per.iter().map(|(k, v)| mean(k, v)).collect();
        let all: Vec<Agreement> = self.per.values().flatten().copied().collect();
        out.push(mean("all", &all));
        out
    }
}
