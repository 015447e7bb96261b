//! The renderer's entry points: [`render_tile`] for the farm and
//! [`render_image`] for a local render. Both produce [`TileSums`]; a whole
//! image is the composition of its tiles, merged pass by pass in order.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};

use glam::Vec2;
use rayon::prelude::*;

use crate::accum::{PassGrid, PixelSums, SampleRange, TileGrid, TileRect, TileSums};
use crate::camera::Camera;
use crate::integrator::{Params, radiance};
use crate::sampler::Sampler;
use crate::scene::Scene;
use crate::settings::RenderSettings;

/// What a render did, for throughput figures.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct RenderStats {
    /// Rays traced: camera, bounce and shadow rays.
    pub rays: u64,
    /// Samples taken (pixels × samples per pixel).
    pub samples: u64,
}

impl std::ops::AddAssign for RenderStats {
    fn add_assign(&mut self, o: Self) {
        self.rays += o.rays;
        self.samples += o.samples;
    }
}

/// Renders `samples` of every pixel of `tile`: per pixel, samples are summed
/// in increasing index order. Rows are spread over the current rayon pool;
/// the result does not depend on the number of threads.
pub fn render_tile(
    scene: &Scene,
    settings: &RenderSettings,
    tile: TileRect,
    samples: SampleRange,
) -> TileSums {
    render_tile_cancellable(scene, settings, tile, samples, &AtomicBool::new(false))
        .expect("never cancelled")
        .0
}

/// [`render_tile`] that gives up (returning `None`) soon after `cancel` is set.
pub fn render_tile_cancellable(
    scene: &Scene,
    settings: &RenderSettings,
    tile: TileRect,
    samples: SampleRange,
    cancel: &AtomicBool,
) -> Option<(TileSums, RenderStats)> {
    let camera_desc = settings.camera.as_ref().unwrap_or(&scene.camera);
    let camera = Camera::new(camera_desc, settings.width, settings.height);
    let params = Params::new(settings);
    let rays = AtomicU64::new(0);
    let width = tile.width() as usize;
    let mut pixels = vec![PixelSums::default(); tile.pixel_count()];
    pixels
        .par_chunks_mut(width)
        .enumerate()
        .for_each(|(row, out)| {
            if cancel.load(Ordering::Relaxed) {
                return;
            }
            let y = tile.y() + row as u32;
            let mut row_rays = 0u64;
            let mut scratch = scene.geometry.scratch();
            for (col, sums) in out.iter_mut().enumerate() {
                let x = tile.x() + col as u32;
                for index in samples.first()..samples.end() {
                    let sampler = Sampler::new(settings.seed, x, y, index);
                    let c = sampler.group(0);
                    let (org, dir, tmax) =
                        camera.ray(x, y, Vec2::new(c[0], c[1]), Vec2::new(c[2], c[3]));
                    let l = radiance(
                        scene,
                        &params,
                        org,
                        dir,
                        tmax,
                        &sampler,
                        &mut row_rays,
                        &mut scratch,
                    );
                    sums.add_sample(l.to_array());
                }
            }
            rays.fetch_add(row_rays, Ordering::Relaxed);
        });
    if cancel.load(Ordering::Relaxed) {
        return None;
    }
    let stats = RenderStats {
        rays: rays.into_inner(),
        samples: tile.pixel_count() as u64 * samples.count() as u64,
    };
    Some((
        TileSums::from_pixels(tile, pixels).expect("one sum per pixel, non-negative"),
        stats,
    ))
}

/// How a local render splits its work: the same tile × pass grid a farm job uses.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ImageJob {
    pub spp: u32,
    pub pass_spp: u32,
    pub tile_size: u32,
}

/// Renders a whole image as the farm would: pass k of every tile, then pass
/// k+1, each tile's pass added to the image in pass order. `progress` gets
/// (samples done, samples total) after every tile.
pub fn render_image(
    scene: &Scene,
    settings: &RenderSettings,
    job: &ImageJob,
    progress: &(dyn Fn(u64, u64) + Sync),
) -> (TileSums, RenderStats) {
    let grid = TileGrid::new(settings.width, settings.height, job.tile_size.max(1))
        .expect("validated size");
    let passes = PassGrid::new(job.pass_spp.max(1), job.spp.max(1)).expect("positive spp");
    let mut image = TileSums::new(grid.image());
    let mut stats = RenderStats::default();
    let total = grid.image().pixel_count() as u64 * passes.target_spp() as u64;
    let done = AtomicU64::new(0);
    let tiles: Vec<TileRect> = grid.tiles().collect();
    for pass in passes.passes() {
        let results: Vec<(TileSums, RenderStats)> = tiles
            .par_iter()
            .map(|&tile| {
                let never = AtomicBool::new(false);
                let r = render_tile_cancellable(scene, settings, tile, pass, &never)
                    .expect("not cancelled");
                let d = done.fetch_add(r.1.samples, Ordering::Relaxed) + r.1.samples;
                progress(d, total);
                r
            })
            .collect();
        for (sums, s) in results {
            image.add(&sums).expect("tile inside image");
            stats += s;
        }
    }
    (image, stats)
}

/// Renders one sample of one pixel and returns its radiance: for tests and tools.
pub fn render_pixel_sample(
    scene: &Scene,
    settings: &RenderSettings,
    x: u32,
    y: u32,
    index: u32,
) -> [f32; 3] {
    let camera = Camera::new(
        settings.camera.as_ref().unwrap_or(&scene.camera),
        settings.width,
        settings.height,
    );
    let params = Params::new(settings);
    let sampler = Sampler::new(settings.seed, x, y, index);
    let c = sampler.group(0);
    let (org, dir, tmax) = camera.ray(x, y, Vec2::new(c[0], c[1]), Vec2::new(c[2], c[3]));
    let mut rays = 0;
    let mut scratch = scene.geometry.scratch();
    radiance(
        scene,
        &params,
        org,
        dir,
        tmax,
        &sampler,
        &mut rays,
        &mut scratch,
    )
    .to_array()
}

// Workers share one compiled scene across threads.
const _: () = {
    const fn is_send_sync<T: Send + Sync>() {}
    is_send_sync::<Scene>();
};
