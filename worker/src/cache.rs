//! Built scenes (with their BVH) by content hash, least recently used evicted.

use std::collections::HashMap;
use std::sync::Arc;

use farm_core::scene::Scene;

pub struct SceneCache {
    /// Hash → (scene, last use stamp).
    entries: HashMap<String, (Arc<Scene>, u64)>,
    /// Most scenes kept.
    capacity: usize,
    /// Monotonic use counter.
    clock: u64,
}

impl SceneCache {
    pub fn new(capacity: usize) -> Self {
        Self {
            entries: HashMap::new(),
            capacity: capacity.max(1),
            clock: 0,
        }
    }

    pub fn get(&mut self, hash: &str) -> Option<Arc<Scene>> {
        self.clock += 1;
        let clock = self.clock;
        self.entries.get_mut(hash).map(|(scene, used)| {
            *used = clock;
            scene.clone()
        })
    }

    pub fn insert(&mut self, hash: String, scene: Arc<Scene>) {
        self.clock += 1;
        if !self.entries.contains_key(&hash)
            && self.entries.len() >= self.capacity
            && let Some(oldest) = self
                .entries
                .iter()
                .min_by_key(|(_, (_, used))| *used)
                .map(|(h, _)| h.clone())
        {
            self.entries.remove(&oldest);
        }
        self.entries.insert(hash, (scene, self.clock));
    }

    pub fn len(&self) -> usize {
        self.entries.len()
    }

    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }
}
