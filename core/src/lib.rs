//! `farm-core`: a physically based CPU path tracer.
//!
//! It knows no network, no async runtime and no protobuf: the farm's
//! services call [`render::render_tile`] and move [`TileSums`] around.
//! A pixel's value depends only on (scene, [`RenderSettings`], pixel,
//! sample index) — see `ARCHITECTURE.md` and `shared/design.md`.

pub mod accum;
mod bsdf;
mod bvh;
mod camera;
mod envmap;
pub mod import;
mod integrator;
#[cfg(feature = "kernels")]
#[doc(hidden)]
pub mod kernels;
mod light;
pub mod output;
mod packet;
mod real;
pub mod render;
mod sampler;
mod sampling;
pub mod scene;
pub mod settings;
mod shape;
#[cfg(test)]
mod stats_test;
mod texture;

/// Which build of the renderer this is: `farm-core <version>+<digest>
/// <arch>`, the digest covering the core's sources and the workspace's
/// locked dependencies (`build.rs`). Two builds with the same name render
/// the same bits; the coordinator refuses workers whose name differs from
/// its own, so that no image merges samples of two renderers.
pub const RENDERER: &str = env!("FARM_CORE_RENDERER");

pub use accum::{
    AccumError, ENCODED_PIXEL_BYTES, PassGrid, PixelSums, SampleRange, TileGrid, TileRect,
    TileSums, max_packed_bytes,
};
pub use render::{ImageJob, RenderStats, render_image, render_tile, render_tile_cancellable};
pub use scene::{Scene, SceneDesc, SceneError};
pub use settings::{IntegratorKind, Limits, RectLightSampling, RenderSettings, SettingsError};
