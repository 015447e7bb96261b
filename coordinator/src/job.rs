//! Jobs: what a user asked for, as persisted in the store.

use std::fmt;
use std::str::FromStr;

use farm_core::{PassGrid, RenderSettings, SampleRange, TileGrid};
use serde::{Deserialize, Serialize};

use crate::auth::Tenant;

/// Identifies a job for its whole life; never reused (the store keeps a counter).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub struct JobId(pub u64);

impl fmt::Display for JobId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}", self.0)
    }
}

impl FromStr for JobId {
    type Err = std::num::ParseIntError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        s.parse().map(JobId)
    }
}

/// The persisted life-cycle state. `queued` and `rendering` are both
/// `Active`; the API tells them apart by whether work has started.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Lifecycle {
    Active,
    Done,
    Failed,
    Cancelled,
}

/// A job as stored: the request plus the bookkeeping that survives restarts.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct JobRecord {
    /// Key of the job in the store and in the API.
    pub id: JobId,
    /// Who submitted it: only this tenant sees the job. Records stored
    /// before tenants existed belong to the default tenant.
    #[serde(default)]
    pub tenant: Tenant,
    /// Optional label given by the user.
    pub name: Option<String>,
    /// Content hash of the scene description the workers fetch.
    pub scene_hash: String,
    /// The built-in name the job was submitted with, if any (for display).
    pub scene_name: Option<String>,
    /// Everything a sample's value depends on besides the scene.
    pub settings: RenderSettings,
    /// Samples per pass: the pass grid is `[k·P, (k+1)·P)`.
    pub pass_spp: u32,
    /// Edge length of the tile grid.
    pub tile_size: u32,
    /// Higher runs first; equal priorities share the workers.
    pub priority: i32,
    /// Every target spp the job has had, increasing; the last is the current
    /// target. Earlier off-grid targets stay pass boundaries, because the
    /// passes up to them may already be merged (see [`passes`]).
    pub spp_history: Vec<u32>,
    /// Per tile, how many of [`passes`] it must merge; `None`: all of them.
    /// Set by an extend to a noise target, where only noisy tiles get more.
    #[serde(default)]
    pub tile_passes: Option<Vec<u32>>,
    /// The noise level the last extend asked for, if it asked for one.
    #[serde(default)]
    pub noise_target: Option<f64>,
    pub lifecycle: Lifecycle,
    /// Why the job failed, in words a user can act on.
    pub failure: Option<String>,
    /// Milliseconds since the Unix epoch.
    pub created_at_ms: u64,
    /// When the first pass of the job was merged.
    #[serde(default)]
    pub started_at_ms: Option<u64>,
    /// When the job last reached its target (cleared by an extend).
    pub finished_at_ms: Option<u64>,
    /// The renderer builds (`farm_core::RENDERER`) that have rendered or
    /// will render this job's passes, in the order they joined: one, unless
    /// a coordinator of another build resumed or extended the job, and then
    /// its image mixes two renderers' samples. Empty for records stored
    /// before builds were recorded (unknown).
    #[serde(default)]
    pub renderers: Vec<String>,
}

impl JobRecord {
    /// Records that `renderer` renders the job's passes from now on;
    /// whether that is news (the record must then be stored again). A job
    /// of unknown builds stays unknown: a later build is not the first.
    pub fn rendered_by(&mut self, renderer: &str) -> bool {
        match self.renderers.last() {
            Some(last) if last != renderer => {
                self.renderers.push(renderer.to_string());
                true
            }
            _ => false,
        }
    }

    pub fn target_spp(&self) -> u32 {
        *self.spp_history.last().expect("a job has a target spp")
    }

    pub fn grid(&self) -> TileGrid {
        TileGrid::new(self.settings.width, self.settings.height, self.tile_size)
            .expect("validated on submission")
    }

    pub fn passes(&self) -> Vec<SampleRange> {
        passes(self.pass_spp, &self.spp_history)
    }
}

/// The sample ranges of a job's passes, in merge order: the pass grid of
/// `pass_spp` up to the final target, additionally split at every earlier
/// target. For targets on the grid this is exactly `PassGrid::passes`, which
/// is what the local renderer uses, so an extended job equals one submitted
/// with the total. Off-grid earlier targets only add a split, and since sums
/// are exact integers the image is still the same bits.
pub fn passes(pass_spp: u32, history: &[u32]) -> Vec<SampleRange> {
    let Some(&target) = history.last() else {
        return Vec::new();
    };
    let Some(grid) = PassGrid::new(pass_spp, target) else {
        return Vec::new();
    };
    let mut out = Vec::with_capacity(grid.len() as usize + history.len());
    for pass in grid.passes() {
        let mut first = pass.first();
        for &split in history {
            if split > first && split < pass.end() {
                out.extend(SampleRange::new(first, split - first));
                first = split;
            }
        }
        out.extend(SampleRange::new(first, pass.end() - first));
    }
    out
}

pub fn now_ms() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_millis() as u64)
        .unwrap_or(0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_renderer_joins_a_job_once_and_unknown_builds_stay_unknown() {
        let record = |renderers: &[&str]| JobRecord {
            renderers: renderers.iter().map(|r| r.to_string()).collect(),
            ..serde_json::from_value(serde_json::json!({
                "id": 1, "name": null, "scene_hash": "h", "scene_name": null,
                "settings": RenderSettings::new(8, 8), "pass_spp": 1, "tile_size": 8,
                "priority": 0, "spp_history": [1], "lifecycle": "active", "failure": null,
                "created_at_ms": 0, "finished_at_ms": null
            }))
            .expect("a record stored before renderers were recorded")
        };
        // Stored before builds were recorded: the field defaults to empty.
        assert!(record(&[]).renderers.is_empty());
        let mut same = record(&["a"]);
        assert!(!same.rendered_by("a"));
        assert_eq!(same.renderers, ["a"]);
        let mut other = record(&["a"]);
        assert!(other.rendered_by("b"));
        assert!(!other.rendered_by("b"));
        assert_eq!(other.renderers, ["a", "b"]);
        let mut unknown = record(&[]);
        assert!(!unknown.rendered_by("b"));
        assert!(unknown.renderers.is_empty());
    }

    fn ranges(p: u32, h: &[u32]) -> Vec<(u32, u32)> {
        passes(p, h).iter().map(|r| (r.first(), r.end())).collect()
    }

    #[test]
    fn on_grid_history_is_the_pass_grid() {
        assert_eq!(ranges(16, &[32, 64]), ranges(16, &[64]));
        assert_eq!(ranges(16, &[40]), vec![(0, 16), (16, 32), (32, 40)]);
    }

    #[test]
    fn off_grid_history_splits_a_pass() {
        assert_eq!(
            ranges(16, &[40, 64]),
            vec![(0, 16), (16, 32), (32, 40), (40, 48), (48, 64)]
        );
    }
}
