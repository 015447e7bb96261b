//! The REST API's request and response bodies (and their OpenAPI schemas),
//! plus the validation that turns a request into a job specification.

use farm_core::scene::CameraDesc;
use farm_core::{IntegratorKind, Limits, RectLightSampling, RenderSettings};
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use crate::auth::Tenant;
use crate::error::FarmError;

/// Bounds on what a job may ask for. Configurable per coordinator.
#[derive(Clone, Copy, Debug)]
pub struct JobLimits {
    /// Image size and depth bounds shared with the local renderer.
    pub render: Limits,
    /// Largest target spp.
    pub max_spp: u32,
    /// Smallest and largest tile edge.
    pub min_tile_size: u32,
    pub max_tile_size: u32,
    /// Largest number of tasks (tiles × passes) of one job, which bounds the
    /// scheduler's memory per job.
    pub max_tasks: u64,
    /// Longest job name in bytes: a name is a label, and every job view
    /// (`GET /jobs` lists them all) carries it.
    pub max_name_bytes: usize,
    /// Lowest and highest priority a job may ask for. Priority decides
    /// before fair share, so an unbounded one lets a tenant starve the
    /// others; the range lets operators keep the top for themselves
    /// (jobs stored with a priority outside it keep theirs).
    pub min_priority: i32,
    pub max_priority: i32,
}

impl Default for JobLimits {
    fn default() -> Self {
        Self {
            // The coordinator keeps a job's sums in memory (80 bytes a
            // pixel once rendered): 8K UHD is about 2.7 GB.
            render: Limits {
                max_width: 16384,
                max_height: 16384,
                max_pixels: 7680 * 4320,
                max_depth: 1024,
            },
            max_spp: 1 << 20,
            min_tile_size: 8,
            max_tile_size: 512,
            max_tasks: 1 << 22,
            max_name_bytes: 256,
            min_priority: -100,
            max_priority: 100,
        }
    }
}

/// The largest seed: 2^53 - 1, the largest integer every JSON client (a
/// JavaScript `Number`, a double) holds exactly, so a seed is echoed back
/// as given. Seeds are hashed into the sampler, so this range is as good
/// as u64's.
pub const MAX_SEED: u64 = (1 << 53) - 1;

/// A number a request gives where an integer is wanted. Taken as any JSON
/// number, so that one out of range or not whole is refused by name and
/// range (`width must be an integer between 1 and 16384`) instead of by
/// serde's type error (`invalid type: floating point 1.8e19, expected u64`).
#[derive(Clone, Debug, Deserialize)]
#[serde(transparent)]
pub struct Integer(serde_json::Number);

impl From<u64> for Integer {
    fn from(v: u64) -> Self {
        Integer(v.into())
    }
}

/// Raw bytes: a scene file as uploaded, or an encoded image.
// Named in the OpenAPI document only.
#[derive(ToSchema)]
#[schema(value_type = String, format = Binary)]
pub struct SceneFile(pub Vec<u8>);

/// Default samples per pass: a pass of a 64² tile of the reference scenes
/// takes a second or two on a few cores.
pub const DEFAULT_PASS_SPP: u32 = 32;
/// Default tile edge.
pub const DEFAULT_TILE_SIZE: u32 = 64;

/// `POST /api/v1/jobs`.
#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct CreateJobRequest {
    /// A built-in scene name (`cornell-box`, `cornell-seed`, `furnace`) or
    /// the hash returned by `POST /api/v1/scenes`.
    #[schema(min_length = 1)]
    pub scene: String,
    /// Image width in pixels (the maximum is the default `--max-size`; a
    /// coordinator may allow less, and width × height is bounded too).
    #[schema(value_type = u32, minimum = 1, maximum = 16384)]
    pub width: Integer,
    /// Image height in pixels (as `width`).
    #[schema(value_type = u32, minimum = 1, maximum = 16384)]
    pub height: Integer,
    /// Target samples per pixel (the maximum is the default `--max-spp`).
    #[schema(value_type = u32, minimum = 1, maximum = 1048576)]
    pub spp: Integer,
    /// Maximum path segments (default 8).
    #[schema(value_type = Option<u32>, minimum = 1, maximum = 1024)]
    pub max_depth: Option<Integer>,
    /// Russian roulette start depth (default 5).
    #[schema(value_type = Option<u32>, minimum = 1)]
    pub rr_depth: Option<Integer>,
    /// `direct`, `path-bsdf`, `path-nee` or `path` (default).
    #[schema(pattern = "^(direct|path-bsdf|path-nee|path)$")]
    pub integrator: Option<String>,
    /// `solid-angle` (default) or `area`.
    #[schema(pattern = "^(solid-angle|area)$")]
    pub rect_light_sampling: Option<String>,
    /// Sampler seed (default 0), at most 2^53 - 1 so every JSON client
    /// holds it exactly.
    #[schema(value_type = Option<u64>, minimum = 0, maximum = 9007199254740991_u64)]
    pub seed: Option<Integer>,
    /// Replaces the scene's camera.
    #[schema(value_type = Option<Object>)]
    pub camera: Option<serde_json::Value>,
    /// Samples per pass (default 32).
    #[schema(value_type = Option<u32>, minimum = 1)]
    pub pass_spp: Option<Integer>,
    /// Tile edge in pixels (default 64).
    #[schema(value_type = Option<u32>, minimum = 8, maximum = 512)]
    pub tile_size: Option<Integer>,
    /// Higher runs first (default 0); within the farm's range (by
    /// default -100 to 100).
    pub priority: Option<i32>,
    /// A label for the job, at most the farm's name limit (by default 256
    /// bytes of UTF-8).
    pub name: Option<String>,
}

/// What [`CreateJobRequest`] asks for once validated.
#[derive(Clone, Debug)]
pub struct JobSpec {
    /// Who asked for it (the job's owner).
    pub tenant: Tenant,
    /// The name or hash as given; resolved by the scheduler.
    pub scene: String,
    pub settings: RenderSettings,
    pub spp: u32,
    pub pass_spp: u32,
    pub tile_size: u32,
    pub priority: i32,
    pub name: Option<String>,
}

/// `value` as an integer in `min..=max` (`max` at most `u32::MAX`), or a
/// message naming the field and its range.
pub fn bounded(field: &str, value: &Integer, min: u64, max: u64) -> Result<u32, FarmError> {
    let max = max.min(u32::MAX as u64);
    match value.0.as_u64() {
        Some(v) if (min..=max).contains(&v) => Ok(v as u32),
        _ => Err(FarmError::Invalid(format!(
            "{field} must be an integer between {min} and {max}, got {}",
            value.0
        ))),
    }
}

/// The seed, bounded by [`MAX_SEED`].
fn seed(value: &Integer) -> Result<u64, FarmError> {
    match value.0.as_u64() {
        Some(v) if v <= MAX_SEED => Ok(v),
        _ => Err(FarmError::Invalid(format!(
            "seed must be an integer between 0 and {MAX_SEED} (2^53 - 1, the largest integer every JSON client holds exactly), got {}",
            value.0
        ))),
    }
}

impl CreateJobRequest {
    pub fn validate(self, tenant: Tenant, limits: &JobLimits) -> Result<JobSpec, FarmError> {
        let width = bounded("width", &self.width, 1, limits.render.max_width as u64)?;
        let height = bounded("height", &self.height, 1, limits.render.max_height as u64)?;
        let spp = bounded("spp", &self.spp, 1, limits.max_spp as u64)?;
        let mut settings = RenderSettings::new(width, height);
        if let Some(d) = &self.max_depth {
            settings.max_depth = bounded("max_depth", d, 1, limits.render.max_depth as u64)?;
        }
        if let Some(d) = &self.rr_depth {
            settings.rr_depth = bounded("rr_depth", d, 1, u32::MAX as u64)?;
        }
        if let Some(name) = &self.integrator {
            settings.integrator = name
                .parse::<IntegratorKind>()
                .map_err(|e| FarmError::Invalid(e.to_string()))?;
        }
        if let Some(s) = &self.rect_light_sampling {
            settings.rect_light_sampling =
                serde_json::from_value::<RectLightSampling>(serde_json::Value::String(s.clone()))
                    .map_err(|_| {
                    FarmError::Invalid(format!(
                        "unknown rect_light_sampling `{s}`: expected solid-angle or area"
                    ))
                })?;
        }
        settings.seed = self.seed.as_ref().map(seed).transpose()?.unwrap_or(0);
        if let Some(camera) = self.camera {
            let camera: CameraDesc = serde_json::from_value(camera)
                .map_err(|e| FarmError::Invalid(format!("camera: {e}")))?;
            settings.camera = Some(camera);
        }
        settings
            .validate(&limits.render)
            .map_err(|e| FarmError::Invalid(e.to_string()))?;
        let pass_spp = match &self.pass_spp {
            Some(p) => bounded("pass_spp", p, 1, limits.max_spp as u64)?,
            None => DEFAULT_PASS_SPP.min(spp),
        };
        let tile_size = match &self.tile_size {
            Some(t) => bounded(
                "tile_size",
                t,
                limits.min_tile_size as u64,
                limits.max_tile_size as u64,
            )?,
            None => DEFAULT_TILE_SIZE,
        };
        let tasks = tasks_of(width, height, tile_size, spp, pass_spp);
        if tasks > limits.max_tasks {
            return Err(FarmError::Invalid(format!(
                "the job would have {tasks} tasks (tiles x passes), more than the limit of {}: use a larger tile_size or pass_spp",
                limits.max_tasks
            )));
        }
        if self.scene.is_empty() {
            return Err(FarmError::Invalid("scene must not be empty".into()));
        }
        if let Some(name) = &self.name
            && name.len() > limits.max_name_bytes
        {
            return Err(FarmError::Invalid(format!(
                "name is {} bytes long, more than the limit of {} bytes: shorten it",
                name.len(),
                limits.max_name_bytes
            )));
        }
        let priority = self.priority.unwrap_or(0);
        if !(limits.min_priority..=limits.max_priority).contains(&priority) {
            return Err(FarmError::Invalid(format!(
                "priority must be between {} and {} on this farm, got {priority}",
                limits.min_priority, limits.max_priority
            )));
        }
        Ok(JobSpec {
            tenant,
            scene: self.scene,
            settings,
            spp,
            pass_spp,
            tile_size,
            priority,
            name: self.name,
        })
    }
}

pub fn tasks_of(width: u32, height: u32, tile_size: u32, spp: u32, pass_spp: u32) -> u64 {
    let tiles = width.div_ceil(tile_size) as u64 * height.div_ceil(tile_size) as u64;
    tiles * spp.div_ceil(pass_spp) as u64
}

/// `POST /api/v1/jobs/{id}/extend`: exactly one of the three (its schema
/// is [`ExtendBody`]; this struct lets the handler say which is missing or
/// doubled rather than serde's "no variant matched").
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExtendRequest {
    /// The new total spp.
    pub spp: Option<Integer>,
    /// Samples per pixel to add to the current target.
    pub add_spp: Option<Integer>,
    /// A noise target (mean relative standard error of a tile's pixels,
    /// e.g. 0.02): only tiles above it get more passes.
    pub noise: Option<f64>,
}

/// The OpenAPI schema of [`ExtendRequest`]: exactly one of its fields.
#[derive(Debug, Deserialize, ToSchema)]
#[serde(untagged)]
#[schema(as = ExtendRequest)]
pub enum ExtendBody {
    /// A new total spp, above the current target.
    Total {
        #[schema(minimum = 1)]
        spp: u32,
    },
    /// Samples per pixel to add to the current target.
    Add {
        #[schema(minimum = 1)]
        add_spp: u32,
    },
    /// A noise target (mean relative standard error of a tile's pixels,
    /// e.g. 0.02): only tiles above it get more passes, and only if the
    /// spp it would take stays within the farm's limit.
    Noise {
        #[schema(exclusive_minimum = 0.0)]
        noise: f64,
    },
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum JobStateView {
    Queued,
    Rendering,
    Done,
    Failed,
    Cancelled,
}

impl JobStateView {
    pub const ALL: [JobStateView; 5] = [
        Self::Queued,
        Self::Rendering,
        Self::Done,
        Self::Failed,
        Self::Cancelled,
    ];

    /// The state as the API spells it.
    pub fn name(self) -> &'static str {
        match self {
            Self::Queued => "queued",
            Self::Rendering => "rendering",
            Self::Done => "done",
            Self::Failed => "failed",
            Self::Cancelled => "cancelled",
        }
    }

    pub fn is_terminal(self) -> bool {
        matches!(self, Self::Done | Self::Failed | Self::Cancelled)
    }
}

/// A job as the API shows it.
#[derive(Clone, Debug, Serialize, ToSchema)]
pub struct JobView {
    pub id: String,
    /// The tenant that owns the job (`default` on a farm without tokens).
    pub tenant: String,
    pub name: Option<String>,
    /// Content hash of the scene.
    pub scene: String,
    /// The built-in name it was submitted with, if any.
    pub scene_name: Option<String>,
    pub state: JobStateView,
    pub width: u32,
    pub height: u32,
    pub integrator: String,
    pub max_depth: u32,
    pub seed: u64,
    /// Target spp.
    pub spp: u32,
    /// Samples every pixel has (minimum over tiles).
    pub spp_reached: u32,
    pub pass_spp: u32,
    pub tile_size: u32,
    pub priority: i32,
    pub tasks_total: u64,
    pub tasks_done: u64,
    /// `tasks_done / tasks_total`.
    pub progress: f64,
    /// Pixel samples merged per second, over the last few seconds.
    pub samples_per_second: f64,
    /// Seconds to completion at the current rate.
    pub eta_seconds: Option<f64>,
    /// Mean relative standard error of the pixels' luminance.
    pub noise: f64,
    /// Milliseconds since the Unix epoch: submitted, first pass merged,
    /// target reached.
    pub created_at_ms: u64,
    pub started_at_ms: Option<u64>,
    pub finished_at_ms: Option<u64>,
    pub failure: Option<String>,
    /// The noise level of the last extend, when it asked for one.
    pub noise_target: Option<f64>,
    /// The renderer builds that render this job's passes, in the order
    /// they joined (`GET /healthz` names the farm's). More than one: a
    /// coordinator of another build resumed or extended the job, and its
    /// image mixes their samples, so it is not bit-identical to a fresh
    /// render by either. Empty for jobs stored before builds were recorded.
    pub renderers: Vec<String>,
}

/// A task a worker is working on.
#[derive(Clone, Debug, Serialize, ToSchema)]
pub struct TaskView {
    pub job: String,
    pub tile: u32,
    pub first_sample: u32,
    pub samples: u32,
}

#[derive(Clone, Debug, Serialize, ToSchema)]
pub struct WorkerView {
    pub id: String,
    pub name: String,
    pub threads: u32,
    /// `idle`, `busy`, `lost` (no contact for 3 lease timeouts) or `quarantined`.
    pub state: String,
    /// The worker's tasks of the caller's jobs (on a farm without tokens:
    /// all its tasks).
    pub current_tasks: Vec<TaskView>,
    /// Tasks it works on for other tenants: counted, never shown, since the
    /// workers are the farm's but a job's id and progress are its owner's.
    pub other_tenants_tasks: u32,
    pub tasks_done: u64,
    pub samples_total: u64,
    pub samples_per_second: f64,
    /// Malformed results sent.
    pub strikes: u32,
    /// Audits (re-renders by another worker) whose bits disagreed with this
    /// worker's: a sign of broken hardware or a miscompiled build.
    pub audit_mismatches: u32,
    pub registered_at_ms: u64,
    pub last_seen_ms_ago: u64,
}

#[derive(Clone, Debug, Serialize, ToSchema)]
pub struct SceneCreated {
    /// SHA-256 of the uploaded bytes; name the scene by it in jobs.
    pub hash: String,
}

#[derive(Clone, Debug, Serialize, ToSchema)]
pub struct ErrorBody {
    /// What went wrong and what to do about it.
    pub error: String,
}
