//! A job's queue of tasks ready to lease, `(pass, tile)`, in progressive
//! order: the lowest pass first, then the lowest tile.
//!
//! It holds runs of passes per tile, not tasks: a job's queue is almost
//! always one run a tile (`[merged, target)`, less what is leased), so a
//! 3840×2160 job of 32,768 spp (2,088,960 tasks, 2,040 tiles) costs about
//! 2,040 runs, where a set of tasks cost ~60 MB and a third of a second
//! to build under the committer. The order is kept by one entry a tile:
//! its lowest queued pass.

use std::collections::{BTreeMap, BTreeSet};

#[derive(Debug, Default)]
pub(super) struct TaskQueue {
    /// Per tile, its queued passes as disjoint, non-adjacent runs
    /// `start → end` (exclusive).
    runs: BTreeMap<u32, BTreeMap<u32, u32>>,
    /// `(lowest queued pass, tile)` of every tile with queued passes.
    order: BTreeSet<(u32, u32)>,
    /// Queued tasks.
    len: usize,
}

impl TaskQueue {
    pub(super) fn len(&self) -> usize {
        self.len
    }

    pub(super) fn is_empty(&self) -> bool {
        self.len == 0
    }

    pub(super) fn clear(&mut self) {
        *self = Self::default();
    }

    /// The run of `tile` that holds `pass`, if any.
    fn run_of(&self, pass: u32, tile: u32) -> Option<(u32, u32)> {
        let (&start, &end) = self.runs.get(&tile)?.range(..=pass).next_back()?;
        (pass < end).then_some((start, end))
    }

    pub(super) fn contains(&self, &(pass, tile): &(u32, u32)) -> bool {
        self.run_of(pass, tile).is_some()
    }

    /// Queues `[first, end)` of `tile`, none of which is queued.
    pub(super) fn insert_run(&mut self, tile: u32, first: u32, end: u32) {
        if first >= end {
            return;
        }
        if let std::collections::btree_map::Entry::Vacant(e) = self.runs.entry(tile) {
            // A fresh job's runs go in whole.
            e.insert(BTreeMap::from([(first, end)]));
            self.order.insert((first, tile));
            self.len += (end - first) as usize;
            return;
        }
        for pass in first..end {
            self.insert(&(pass, tile));
        }
    }

    /// Queues one task; false if it was queued already.
    pub(super) fn insert(&mut self, &(pass, tile): &(u32, u32)) -> bool {
        if self.contains(&(pass, tile)) {
            return false;
        }
        let old_low = self.lowest(tile);
        let runs = self.runs.entry(tile).or_default();
        let before = runs
            .range(..pass)
            .next_back()
            .map(|(&s, &e)| (s, e))
            .filter(|&(_, e)| e == pass);
        let after = runs.get(&(pass + 1)).copied();
        match (before, after) {
            (Some((s, _)), Some(e)) => {
                runs.remove(&(pass + 1));
                runs.insert(s, e);
            }
            (Some((s, _)), None) => {
                runs.insert(s, pass + 1);
            }
            (None, Some(e)) => {
                runs.remove(&(pass + 1));
                runs.insert(pass, e);
            }
            (None, None) => {
                runs.insert(pass, pass + 1);
            }
        }
        self.len += 1;
        self.reorder(tile, old_low);
        true
    }

    /// Takes one task out of the queue; false if it was not queued.
    pub(super) fn remove(&mut self, &(pass, tile): &(u32, u32)) -> bool {
        let Some((start, end)) = self.run_of(pass, tile) else {
            return false;
        };
        let old_low = self.lowest(tile);
        let runs = self.runs.get_mut(&tile).expect("the run's tile");
        runs.remove(&start);
        if start < pass {
            runs.insert(start, pass);
        }
        if pass + 1 < end {
            runs.insert(pass + 1, end);
        }
        if runs.is_empty() {
            self.runs.remove(&tile);
        }
        self.len -= 1;
        self.reorder(tile, old_low);
        true
    }

    /// The first task in progressive order, taken out of the queue.
    pub(super) fn pop_first(&mut self) -> Option<(u32, u32)> {
        let &(pass, tile) = self.order.first()?;
        self.remove(&(pass, tile));
        Some((pass, tile))
    }

    /// Every queued run, `(tile, first pass, end pass)`.
    pub(super) fn runs(&self) -> impl Iterator<Item = (u32, u32, u32)> + '_ {
        self.runs
            .iter()
            .flat_map(|(&tile, runs)| runs.iter().map(move |(&s, &e)| (tile, s, e)))
    }

    fn lowest(&self, tile: u32) -> Option<u32> {
        self.runs.get(&tile)?.first_key_value().map(|(&s, _)| s)
    }

    /// Keeps `order` on the tile's lowest queued pass after a change.
    fn reorder(&mut self, tile: u32, old_low: Option<u32>) {
        let new_low = self.lowest(tile);
        if new_low != old_low {
            if let Some(p) = old_low {
                self.order.remove(&(p, tile));
            }
            if let Some(p) = new_low {
                self.order.insert((p, tile));
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The same operations on the queue and on a plain set of tasks give
    /// the same contents and the same progressive order.
    #[test]
    fn it_behaves_as_a_set_of_tasks_in_progressive_order() {
        let mut queue = TaskQueue::default();
        let mut set = BTreeSet::new();
        // A deterministic mix of inserts, removes and pops over 5 tiles
        // of 40 passes.
        let mut x = 12345u64;
        for step in 0..20_000 {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            let key = ((x % 40) as u32, ((x >> 8) % 5) as u32);
            match (x >> 16) % 4 {
                0 | 1 => assert_eq!(queue.insert(&key), set.insert(key), "{step}"),
                2 => assert_eq!(queue.remove(&key), set.remove(&key), "{step}"),
                _ => assert_eq!(queue.pop_first(), set.pop_first(), "{step}"),
            }
            assert_eq!(queue.len(), set.len());
            assert_eq!(queue.contains(&key), set.contains(&key));
        }
        let from_runs: BTreeSet<(u32, u32)> = queue
            .runs()
            .flat_map(|(t, s, e)| (s..e).map(move |p| (p, t)))
            .collect();
        assert_eq!(from_runs, set);
        while let Some(k) = queue.pop_first() {
            assert_eq!(Some(k), set.pop_first());
        }
        assert!(set.is_empty() && queue.is_empty());
    }

    #[test]
    fn a_fresh_job_is_one_run_a_tile() {
        let mut queue = TaskQueue::default();
        for tile in 0..2040 {
            queue.insert_run(tile, 0, 1024);
        }
        assert_eq!(queue.len(), 2040 * 1024);
        assert_eq!(queue.runs().count(), 2040);
        assert_eq!(queue.pop_first(), Some((0, 0)));
        assert_eq!(queue.pop_first(), Some((0, 1)));
        assert!(queue.remove(&(1, 0)) && !queue.remove(&(1, 0)));
        assert_eq!(queue.runs().filter(|&(t, _, _)| t == 0).count(), 1);
        assert!(queue.insert(&(0, 0)));
        assert_eq!(queue.runs().filter(|&(t, _, _)| t == 0).count(), 2);
    }
}
