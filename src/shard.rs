//! `--shard I/N`: a fixed, disjoint share of a job's work items, so N processes (array jobs on N
//! machines) together do exactly the unsharded work. Item k belongs to shard `k mod N` (1-based
//! `I = k mod N + 1`): interleaved, so every shard gets a like mix of tasks and variants.

use crate::error::{Error, Result};
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct Shard {
    /// 1-based.
    pub index: usize,
    pub count: usize,
}

impl Default for Shard {
    fn default() -> Self {
        Shard::WHOLE
    }
}

impl Shard {
    /// All the work: shard 1 of 1.
    pub const WHOLE: Shard = Shard { index: 1, count: 1 };

    /// `I/N` with 1 <= I <= N.
    pub fn parse(s: &str) -> Result<Shard> {
        let bad = || {
            Error::Invalid(format!(
                "--shard {s:?}: expected I/N with 1 <= I <= N (1-based), e.g. 1/4"
            ))
        };
        let (i, n) = s.trim().split_once('/').ok_or_else(bad)?;
        let (index, count): (usize, usize) = (
            i.trim().parse().map_err(|_| bad())?,
            n.trim().parse().map_err(|_| bad())?,
        );
        if count == 0 || index == 0 || index > count {
            return Err(bad());
        }
        Ok(Shard { index, count })
    }

    /// Whether work item `k` (0-based) is this shard's.
    pub fn owns(&self, k: usize) -> bool {
        k % self.count == self.index - 1
    }

    pub fn is_whole(&self) -> bool {
        self.count == 1
    }
}

impl std::fmt::Display for Shard {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}/{}", self.index, self.count)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shards_partition_the_items_and_bad_forms_are_refused() {
        let shards: Vec<Shard> = (1..=3)
            .map(|i| Shard::parse(&format!("{i}/3")).unwrap())
            .collect();
        for k in 0..20 {
            assert_eq!(shards.iter().filter(|s| s.owns(k)).count(), 1, "item {k}");
        }
        assert!(Shard::WHOLE.owns(7));
        for bad in ["0/2", "3/2", "1/0", "x", "1/", "/2", "1-2", "-1/2"] {
            let e = Shard::parse(bad).unwrap_err().to_string();
            assert!(e.contains("expected I/N"), "{bad}: {e}");
        }
        assert_eq!(Shard::parse(" 2 / 5 ").unwrap().to_string(), "2/5");
    }
}
