//! A set of byte ranges, kept merged.

/// Disjoint, non-adjacent, sorted half-open ranges `[start, end)`.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub(crate) struct RangeSet {
    ranges: Vec<(u64, u64)>,
}

impl RangeSet {
    /// Adds `[start, end)`, merging with what it touches; returns how many bytes were new.
    pub(crate) fn insert(&mut self, start: u64, end: u64) -> u64 {
        if start >= end {
            return 0;
        }
        let before = self.len();
        // First range that ends at or after `start` (it may touch or overlap).
        let i = self.ranges.partition_point(|&(_, e)| e < start);
        let mut j = i;
        let (mut s, mut e) = (start, end);
        while j < self.ranges.len() && self.ranges[j].0 <= end {
            s = s.min(self.ranges[j].0);
            e = e.max(self.ranges[j].1);
            j += 1;
        }
        self.ranges.splice(i..j, [(s, e)]);
        self.len() - before
    }

    /// Removes `[start, end)`; returns how many bytes were removed.
    pub(crate) fn remove(&mut self, start: u64, end: u64) -> u64 {
        if start >= end {
            return 0;
        }
        let before = self.len();
        let mut out = Vec::with_capacity(self.ranges.len() + 1);
        for &(s, e) in &self.ranges {
            if e <= start || s >= end {
                out.push((s, e));
                continue;
            }
            if s < start {
                out.push((s, start));
            }
            if e > end {
                out.push((end, e));
            }
        }
        self.ranges = out;
        before - self.len()
    }

    /// Removes everything.
    pub(crate) fn clear(&mut self) {
        self.ranges.clear();
    }

    /// Total bytes covered.
    pub(crate) fn len(&self) -> u64 {
        self.ranges.iter().map(|&(s, e)| e - s).sum()
    }

    /// Whether nothing is covered.
    #[cfg(test)]
    pub(crate) fn is_empty(&self) -> bool {
        self.ranges.is_empty()
    }

    /// Whether `[start, end)` is entirely covered.
    pub(crate) fn covers(&self, start: u64, end: u64) -> bool {
        start >= end || self.ranges.iter().any(|&(s, e)| s <= start && end <= e)
    }

    /// Whether any byte of `[start, end)` is covered.
    #[cfg(test)]
    pub(crate) fn intersects(&self, start: u64, end: u64) -> bool {
        self.ranges.iter().any(|&(s, e)| s < end && start < e)
    }

    /// The ranges, sorted.
    pub(crate) fn iter(&self) -> impl Iterator<Item = (u64, u64)> + '_ {
        self.ranges.iter().copied()
    }

    /// The first run of `[0, total)` covered by neither `self` nor `other`.
    pub(crate) fn first_gap(&self, other: &RangeSet, total: u64) -> Option<(u64, u64)> {
        let mut pos = 0;
        let mut a = self.ranges.iter().peekable();
        let mut b = other.ranges.iter().peekable();
        while pos < total {
            // Skip ranges that end before pos; step over one that covers pos.
            let mut moved = false;
            for it in [&mut a, &mut b] {
                while let Some(&&(s, e)) = it.peek() {
                    if e <= pos {
                        it.next();
                    } else if s <= pos {
                        pos = e;
                        it.next();
                        moved = true;
                    } else {
                        break;
                    }
                }
            }
            if moved {
                continue;
            }
            let next_start = [a.peek(), b.peek()]
                .into_iter()
                .flatten()
                .map(|&&(s, _)| s)
                .min()
                .unwrap_or(total)
                .min(total);
            return (pos < next_start).then_some((pos, next_start));
        }
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn set(ranges: &[(u64, u64)]) -> RangeSet {
        let mut s = RangeSet::default();
        for &(a, b) in ranges {
            s.insert(a, b);
        }
        s
    }

    #[test]
    fn inserts_merge_in_any_order() {
        let mut s = RangeSet::default();
        assert_eq!(s.insert(20, 30), 10);
        assert_eq!(s.insert(0, 10), 10);
        assert_eq!(s.insert(10, 20), 10, "adjacent ranges merge");
        assert_eq!(s.iter().collect::<Vec<_>>(), [(0, 30)]);
        assert_eq!(s.insert(5, 25), 0, "already covered");
        assert_eq!(s.insert(25, 40), 10);
        assert_eq!(s.insert(50, 50), 0);
        assert_eq!(s.iter().collect::<Vec<_>>(), [(0, 40)]);
        let t = set(&[(50, 60), (0, 5), (30, 35), (4, 31)]);
        assert_eq!(t.iter().collect::<Vec<_>>(), [(0, 35), (50, 60)]);
        assert_eq!(t.len(), 45);
        assert!(t.covers(1, 35) && !t.covers(30, 51) && t.covers(7, 7));
        assert!(t.intersects(34, 50) && !t.intersects(35, 50));
    }

    #[test]
    fn remove_splits() {
        let mut s = set(&[(0, 100)]);
        assert_eq!(s.remove(10, 20), 10);
        assert_eq!(s.remove(90, 200), 10);
        assert_eq!(s.remove(50, 50), 0);
        assert_eq!(s.iter().collect::<Vec<_>>(), [(0, 10), (20, 90)]);
        s.clear();
        assert!(s.is_empty());
    }

    #[test]
    fn gaps_skip_both_sets() {
        let acked = set(&[(0, 10), (30, 40)]);
        let flying = set(&[(10, 20)]);
        assert_eq!(acked.first_gap(&flying, 100), Some((20, 30)));
        assert_eq!(acked.first_gap(&RangeSet::default(), 100), Some((10, 30)));
        let full = set(&[(0, 20), (30, 100)]);
        assert_eq!(full.first_gap(&set(&[(20, 30)]), 100), None);
        assert_eq!(RangeSet::default().first_gap(&RangeSet::default(), 0), None);
        assert_eq!(
            set(&[(5, 200)]).first_gap(&RangeSet::default(), 100),
            Some((0, 5))
        );
        assert_eq!(set(&[(0, 5)]).first_gap(&RangeSet::default(), 3), None);
        assert_eq!(
            set(&[(0, 10)]).first_gap(&set(&[(5, 15), (15, 20)]), 30),
            Some((20, 30))
        );
    }
}
