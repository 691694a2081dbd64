//! Per-op timing table from GPU timestamp queries (see `graph::Executable::profile`).

use std::collections::BTreeMap;
use std::fmt;

/// One row: all dispatches of one op kind.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct OpTiming {
    pub op: String,
    pub count: usize,
    pub total_ns: f64,
    pub flops: f64,
    pub bytes: f64,
}

impl OpTiming {
    pub fn mean_ns(&self) -> f64 {
        self.total_ns / self.count.max(1) as f64
    }

    pub fn gflops(&self) -> f64 {
        if self.total_ns > 0.0 {
            self.flops / self.total_ns
        } else {
            0.0
        }
    }

    pub fn gbps(&self) -> f64 {
        if self.total_ns > 0.0 {
            self.bytes / self.total_ns
        } else {
            0.0
        }
    }
}

/// How many single dispatches the table lists after the per-op rows.
const SLOWEST_SHOWN: usize = 12;

#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct ProfileReport {
    pub adapter: String,
    pub rows: Vec<OpTiming>,
    /// Per dispatch in recording order: (node name, op, ns).
    pub dispatches: Vec<(String, String, f64)>,
}

impl ProfileReport {
    pub fn new(adapter: String) -> Self {
        ProfileReport {
            adapter,
            ..Default::default()
        }
    }

    pub fn record(&mut self, node: &str, op: &str, ns: f64, flops: f64, bytes: f64) {
        self.dispatches.push((node.to_string(), op.to_string(), ns));
        match self.rows.iter_mut().find(|r| r.op == op) {
            Some(row) => {
                row.count += 1;
                row.total_ns += ns;
                row.flops += flops;
                row.bytes += bytes;
            }
            None => self.rows.push(OpTiming {
                op: op.to_string(),
                count: 1,
                total_ns: ns,
                flops,
                bytes,
            }),
        }
    }

    pub fn total_ns(&self) -> f64 {
        self.rows.iter().map(|r| r.total_ns).sum()
    }

    /// Rows sorted by total time, largest first.
    pub fn sorted(&self) -> Vec<OpTiming> {
        let mut rows = self.rows.clone();
        rows.sort_by(|a, b| b.total_ns.total_cmp(&a.total_ns));
        rows
    }

    /// The `n` slowest dispatches, slowest first: (node name, op, ns).
    pub fn slowest(&self, n: usize) -> Vec<(String, String, f64)> {
        let mut d = self.dispatches.clone();
        d.sort_by(|a, b| b.2.total_cmp(&a.2));
        d.truncate(n);
        d
    }

    /// Merges another report (e.g. of a later chunk of dispatches) into this one.
    pub fn merge(&mut self, other: ProfileReport) {
        let mut by_op: BTreeMap<String, OpTiming> =
            self.rows.drain(..).map(|r| (r.op.clone(), r)).collect();
        for r in other.rows {
            let e = by_op.entry(r.op.clone()).or_insert_with(|| OpTiming {
                op: r.op.clone(),
                ..Default::default()
            });
            e.count += r.count;
            e.total_ns += r.total_ns;
            e.flops += r.flops;
            e.bytes += r.bytes;
        }
        self.rows = by_op.into_values().collect();
        self.dispatches.extend(other.dispatches);
    }
}

impl fmt::Display for ProfileReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let total = self.total_ns();
        writeln!(f, "GPU time per op on {} (timestamp queries)", self.adapter)?;
        writeln!(
            f,
            "{:<28} {:>7} {:>11} {:>11} {:>7} {:>9} {:>8}",
            "op", "count", "total ms", "mean us", "%", "GFLOP/s", "GB/s"
        )?;
        for r in self.sorted() {
            writeln!(
                f,
                "{:<28} {:>7} {:>11.3} {:>11.1} {:>6.1}% {:>9.2} {:>8.2}",
                r.op,
                r.count,
                r.total_ns / 1e6,
                r.mean_ns() / 1e3,
                100.0 * r.total_ns / total.max(1.0),
                r.gflops(),
                r.gbps()
            )?;
        }
        writeln!(
            f,
            "{:<28} {:>7} {:>11.3}",
            "total",
            self.dispatches.len(),
            total / 1e6
        )?;
        write!(f, "slowest dispatches:")?;
        for (node, op, ns) in self.slowest(SLOWEST_SHOWN) {
            write!(
                f,
                "\n  {:>9.1} us {:>5.1}%  {op:<24} {node}",
                ns / 1e3,
                100.0 * ns / total.max(1.0)
            )?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn aggregates_by_op_and_derives_rates() {
        let mut p = ProfileReport::new("test".into());
        p.record("a", "matmul", 1000.0, 2e6, 1e3);
        p.record("b", "matmul", 3000.0, 2e6, 1e3);
        p.record("c", "add", 500.0, 0.0, 4e3);
        let rows = p.sorted();
        assert_eq!(rows[0].op, "matmul");
        assert_eq!(rows[0].count, 2);
        assert!((rows[0].gflops() - 1000.0).abs() < 1e-9);
        assert!((rows[0].mean_ns() - 2000.0).abs() < 1e-9);
        assert!((p.total_ns() - 4500.0).abs() < 1e-9);
        assert!(p.to_string().contains("matmul"));
        let slow = p.slowest(2);
        assert_eq!(slow.len(), 2);
        assert_eq!(slow[0].0, "b");
        assert_eq!(slow[1].0, "a");
        assert!(p.to_string().contains("slowest dispatches"));
    }
}
