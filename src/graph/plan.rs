//! Liveness-based memory planning: "greedy by size" shared-object assignment (Pisarchyk & Lee,
//! arXiv 2001.03288). Each intermediate tensor is an interval [first, last] over the node order;
//! tensors whose intervals do not overlap may share one buffer.

/// A buffer request: live from node `first` to node `last` inclusive.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Interval {
    pub first: usize,
    pub last: usize,
    pub bytes: u64,
}

impl Interval {
    fn overlaps(&self, other: &Interval) -> bool {
        self.first <= other.last && other.first <= self.last
    }
}

#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct MemoryPlan {
    /// Shared object index for each request, in request order.
    pub assignment: Vec<usize>,
    /// Size in bytes of each shared object.
    pub objects: Vec<u64>,
}

impl MemoryPlan {
    pub fn total_bytes(&self) -> u64 {
        self.objects.iter().sum()
    }
}

/// Assigns requests to shared objects, largest first. Because sizes are visited in decreasing
/// order, any object a request can join is already large enough; among the objects whose users
/// do not overlap it, the smallest is taken so big buffers stay free for big tensors.
pub fn greedy_by_size(requests: &[Interval]) -> MemoryPlan {
    let mut order: Vec<usize> = (0..requests.len()).collect();
    order.sort_by(|&a, &b| {
        requests[b]
            .bytes
            .cmp(&requests[a].bytes)
            .then(requests[a].first.cmp(&requests[b].first))
    });
    let mut objects: Vec<u64> = Vec::new();
    let mut users: Vec<Vec<Interval>> = Vec::new();
    let mut assignment = vec![usize::MAX; requests.len()];
    for i in order {
        let r = requests[i];
        let best = (0..objects.len())
            .filter(|&o| users[o].iter().all(|u| !u.overlaps(&r)))
            .min_by_key(|&o| objects[o]);
        let o = match best {
            Some(o) => o,
            None => {
                objects.push(r.bytes);
                users.push(Vec::new());
                objects.len() - 1
            }
        };
        users[o].push(r);
        assignment[i] = o;
    }
    MemoryPlan {
        assignment,
        objects,
    }
}

/// Largest sum of bytes live at any one node: the lower bound any assignment can reach.
pub fn peak_live_bytes(requests: &[Interval]) -> u64 {
    let end = requests.iter().map(|r| r.last + 1).max().unwrap_or(0);
    (0..end)
        .map(|t| {
            requests
                .iter()
                .filter(|r| r.first <= t && t <= r.last)
                .map(|r| r.bytes)
                .sum::<u64>()
        })
        .max()
        .unwrap_or(0)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn check_valid(reqs: &[Interval], plan: &MemoryPlan) {
        for (i, a) in reqs.iter().enumerate() {
            assert!(plan.objects[plan.assignment[i]] >= a.bytes);
            for (j, b) in reqs.iter().enumerate().skip(i + 1) {
                if plan.assignment[i] == plan.assignment[j] {
                    assert!(
                        !a.overlaps(b),
                        "requests {i} and {j} overlap but share an object"
                    );
                }
            }
        }
    }

    #[test]
    fn chain_reuses_two_buffers() {
        // A chain x1 -> x2 -> ... : each tensor is live from its producer to its one consumer.
        let reqs: Vec<Interval> = (0..10)
            .map(|i| Interval {
                first: i,
                last: i + 1,
                bytes: 1000,
            })
            .collect();
        let plan = greedy_by_size(&reqs);
        check_valid(&reqs, &plan);
        assert_eq!(plan.objects.len(), 2);
        assert_eq!(plan.total_bytes(), peak_live_bytes(&reqs));
    }

    #[test]
    fn random_interval_sets_are_valid_and_beat_no_reuse() {
        let mut s = 12345u64;
        let mut next = |m: u64| {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (s >> 33) % m
        };
        for _ in 0..50 {
            let n = 1 + next(40) as usize;
            let reqs: Vec<Interval> = (0..n)
                .map(|_| {
                    let first = next(30) as usize;
                    Interval {
                        first,
                        last: first + next(6) as usize,
                        bytes: 1 + next(1 << 20),
                    }
                })
                .collect();
            let plan = greedy_by_size(&reqs);
            check_valid(&reqs, &plan);
            let naive: u64 = reqs.iter().map(|r| r.bytes).sum();
            assert!(plan.total_bytes() <= naive);
            assert!(plan.total_bytes() >= peak_live_bytes(&reqs));
        }
    }
}
