//! The renderer's entry points: [`render_tile`] for the farm and
//! [`render_image`] for a local render. Both produce [`TileSums`]; a whole
//! image is the composition of its tiles, merged pass by pass in order.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};

use glam::{Vec2, Vec3};
use rayon::prelude::*;

use crate::accum::{PassGrid, PixelSums, SampleRange, TileGrid, TileRect, TileSums};
#[cfg(target_arch = "x86_64")]
use crate::bvh::Avx2Nodes;
use crate::bvh::{NodeTest, Scratch, SseNodes};
use crate::camera::Camera;
use crate::integrator::{Params, radiance};
#[cfg(target_arch = "x86_64")]
use crate::integrator::{Path, step_lanes};
#[cfg(target_arch = "x86_64")]
use crate::packet::{Avx2, FlatGeometry, LANES, RayPacket};
#[cfg(target_arch = "x86_64")]
use crate::sampler;
use crate::sampler::{PixelSampler, Sampler};
#[cfg(target_arch = "x86_64")]
use crate::sampling::cosine_hemisphere_lanes;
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
            let row = Row {
                scene,
                params: &params,
                camera: &camera,
                seed: settings.seed,
                x: tile.x(),
                y: tile.y() + row as u32,
                samples,
            };
            rays.fetch_add(row.render(out), Ordering::Relaxed);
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

/// Whether the CPU runs the copies of the hot loops compiled for
/// `sse3,ssse3,sse4.1,sse4.2,popcnt` (see [`Row::render`]); detected once.
#[cfg(target_arch = "x86_64")]
#[inline]
pub(crate) fn cpu_is_x86_64_v2() -> bool {
    std::arch::is_x86_feature_detected!("sse4.2") && std::arch::is_x86_feature_detected!("popcnt")
}

/// One row of a tile to render: everything the innermost loop reads.
struct Row<'a> {
    scene: &'a Scene,
    params: &'a Params,
    camera: &'a Camera,
    seed: u64,
    /// First pixel of the row.
    x: u32,
    y: u32,
    samples: SampleRange,
}

impl Row<'_> {
    /// Adds the row's samples to `out` (one entry per pixel) and returns
    /// the rays traced. On x86-64 CPUs with SSE4.2 and POPCNT (x86-64-v2:
    /// every one since 2009–2011) it runs a copy of the whole loop compiled
    /// for them: `popcnt` and SSE4.1's rounding and blends replace multi-instruction
    /// sequences in the traversal and shading (+8–10 % samples/s on the
    /// Cornell box here). The baseline build stays for older CPUs. Both
    /// compute the same IEEE operations in the same order — Rust contracts
    /// no multiply-add into an FMA — so they give the same bits (tested).
    ///
    /// Scenes small enough for a flat primitive list ([`FlatGeometry`])
    /// trace eight paths at a time, their rays in packets; where the CPU
    /// has AVX2 that runs in a third copy, a packet test per instruction.
    /// Other scenes run, on AVX2 CPUs, a fourth copy of the scalar loop
    /// whose walks through large trees test eight children per
    /// instruction ([`Avx2Nodes`]).
    fn render(&self, out: &mut [PixelSums]) -> u64 {
        #[cfg(target_arch = "x86_64")]
        if cpu_is_x86_64_v2() {
            if let Some(avx) = Avx2::detect() {
                if let Some(flat) = self.scene.geometry.flat() {
                    // SAFETY: the CPU has the features the clone is compiled for.
                    return unsafe { self.render_avx2(flat, avx, out) };
                }
                // SAFETY: the CPU has the features the clone is compiled for.
                return unsafe { self.render_avx2_tree(Avx2Nodes::from(avx), out) };
            }
            // SAFETY: the CPU has the features the clone is compiled for.
            return unsafe { self.render_x86_64_v2(out) };
        }
        self.render_portable(SseNodes, out)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "sse3,ssse3,sse4.1,sse4.2,popcnt")]
    fn render_x86_64_v2(&self, out: &mut [PixelSums]) -> u64 {
        self.render_portable(SseNodes, out)
    }

    /// x86-64-v2 plus AVX and AVX2 (no FMA) for scenes without packets:
    /// the same scalar loop, its large trees walked with the eight-wide
    /// node test.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "sse3,ssse3,sse4.1,sse4.2,popcnt,avx,avx2")]
    fn render_avx2_tree(&self, test: Avx2Nodes, out: &mut [PixelSums]) -> u64 {
        self.render_portable(test, out)
    }

    /// x86-64-v2 plus AVX and AVX2 (no FMA: Rust contracts nothing into
    /// one, and the lanes must round as the scalar code does).
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "sse3,ssse3,sse4.1,sse4.2,popcnt,avx,avx2")]
    fn render_avx2(&self, flat: &FlatGeometry, avx: Avx2, out: &mut [PixelSums]) -> u64 {
        self.render_packets(flat, avx, out)
    }

    /// The loop itself, inlined into each compiled copy.
    #[inline(always)]
    fn render_portable(&self, test: impl NodeTest, out: &mut [PixelSums]) -> u64 {
        let mut rays = 0u64;
        let mut scratch = self.scene.geometry.scratch();
        for (col, sums) in out.iter_mut().enumerate() {
            let x = self.x + col as u32;
            let pixel = PixelSampler::new(self.seed, x, self.y);
            for index in self.samples.first()..self.samples.end() {
                let sampler = pixel.sample(index);
                let l = trace_sample(
                    test,
                    self.scene,
                    self.params,
                    self.camera,
                    (x, self.y),
                    &sampler,
                    &mut rays,
                    &mut scratch,
                );
                sums.add_sample(l.to_array());
            }
        }
        rays
    }

    /// The row's samples as paths eight at a time, one per lane: the
    /// closest-hit rays of all eight traced as one packet, then their shadow
    /// rays as another; a lane whose path ends takes the row's next sample.
    /// The paths step together too, one per lane where they scatter at a
    /// diffuse surface ([`step_lanes`]). A path computes what it would
    /// alone ([`Path`]), and the sums are
    /// exact integers (order-free), so the bits are those of the loop above.
    #[cfg(target_arch = "x86_64")]
    #[inline(always)]
    fn render_packets(&self, flat: &FlatGeometry, avx: Avx2, out: &mut [PixelSums]) -> u64 {
        let per_pixel = self.samples.count() as usize;
        let total = out.len() * per_pixel;
        let mut next = 0usize;
        let mut rays = 0u64;
        let mut lanes: [Option<(Path, usize)>; LANES] = Default::default();
        let mut packet = RayPacket::default();
        let mut shadows = RayPacket::default();
        let mut cameras = CameraRays::default();
        let draw_second =
            self.scene.light_choice.is_choice() || self.scene.delta_light_choice.is_choice();
        loop {
            let mut busy = false;
            // What the vertices these rays reach draw, gathered for all
            // eight paths at once below.
            let mut samplers = [Sampler::default(); LANES];
            let mut firsts = [0u32; LANES];
            let mut seconds = [0u32; LANES];
            for (l, lane) in lanes.iter_mut().enumerate() {
                if lane.is_none() && next < total {
                    if cameras.taken == cameras.len {
                        cameras.draw(self, avx, next, total);
                    }
                    let k = cameras.taken;
                    cameras.taken += 1;
                    next += 1;
                    let (org, dir, tmax) = cameras.ray(k);
                    let path = Path::new_undrawn(org, dir, tmax, cameras.sampler[k]);
                    *lane = Some((path, cameras.col[k]));
                    packet.set(l, org, dir, tmax);
                }
                if let Some((path, _)) = lane {
                    let (sampler, groups) = path.next_groups();
                    (samplers[l], firsts[l], seconds[l]) = (sampler, groups[0], groups[1]);
                    busy = true;
                }
            }
            if !busy {
                return rays;
            }
            // The second group only where most vertices read it (the choice
            // between several lights).
            let first = sampler::lanes::groups(avx, &samplers, &firsts);
            let second = draw_second.then(|| sampler::lanes::groups(avx, &samplers, &seconds));
            // The diffuse BSDF's direction for each lane's (BSDF) pair.
            let mut cosine = [[0f32; LANES]; 3];
            let [x, y, z] =
                cosine_hemisphere_lanes(avx, avx.load(&first.dims[2]), avx.load(&first.dims[3]));
            x.store(&mut cosine[0]);
            y.store(&mut cosine[1]);
            z.store(&mut cosine[2]);
            // Given in a loop of their own, before the packet: given in the
            // step loop, just before the step reads them, the render was
            // 10 % slower (192², 64 spp, 1 thread, medians of ten),
            // presumably loads missing store forwarding.
            for (l, lane) in lanes.iter_mut().enumerate() {
                if let Some((path, _)) = lane {
                    let c = Vec3::new(cosine[0][l], cosine[1][l], cosine[2][l]);
                    path.give_samples(first.lane(l), second.map(|s| s.lane(l)), c);
                }
            }
            let hits = flat.closest_hits(avx, &packet);
            rays += lanes.iter().flatten().count() as u64;
            let (mut direct, has_shadow) = step_lanes(
                avx,
                self.scene,
                self.params,
                lanes.each_mut().map(|l| l.as_mut().map(|(path, _)| path)),
                &hits,
                &cosine,
                &mut packet,
                &mut shadows,
            );
            let blocked = if has_shadow != 0 {
                flat.occluded_packet(avx, &shadows)
            } else {
                0
            };
            rays += has_shadow.count_ones() as u64;
            // Blocked lanes' contributions zeroed without a branch per lane
            // (whether a shadow ray is blocked is a coin toss to the branch
            // predictor); adding a zero changes no sum (radiance is never
            // −0, and the sums are integers anyway).
            let reaches = avx.mask(has_shadow & !blocked);
            let zero = avx.splat(0.0);
            for d in &mut direct {
                reaches.select(avx.load(d), zero).store(d);
            }
            // Scalar code follows (see `Avx2::zero_upper`).
            avx.zero_upper();
            for (l, lane) in lanes.iter_mut().enumerate() {
                let Some((path, col)) = lane else { continue };
                path.add_direct(Vec3::new(direct[0][l], direct[1][l], direct[2][l]));
                if !packet.is_set(l) {
                    out[*col].add_sample_avx2(avx, path.radiance().to_array());
                    *lane = None;
                }
            }
        }
    }
}

/// The row's next camera rays, drawn eight samples at a time: their
/// camera groups (group 0) in the sampler's lanes and, for a pinhole
/// camera, their directions in lanes too
/// ([`Camera::pinhole_directions`]). A lane whose path ends takes the next
/// one. Drawn for each refilled lane alone, two or three per step, a
/// scalar group and a scalar camera ray were ~12 % of the render loop
/// (perf, inline-attributed).
#[cfg(target_arch = "x86_64")]
#[derive(Default)]
struct CameraRays {
    /// The samples' samplers, for their paths to draw from.
    sampler: [Sampler; LANES],
    /// The samples' columns in the row, for their sums.
    col: [usize; LANES],
    /// The camera rays, axis by axis (what `Camera::ray` returns).
    org: [[f32; LANES]; 3],
    dir: [[f32; LANES]; 3],
    tmax: [f32; LANES],
    /// Entries `taken..len` are still to be taken.
    taken: usize,
    len: usize,
    /// The last pixel drawn and its sampler: a pixel's samples come one
    /// after another, so its key is hashed once, as in the portable loop.
    pixel: Option<(usize, PixelSampler)>,
}

#[cfg(target_arch = "x86_64")]
impl CameraRays {
    /// Draws the row's samples `next..` (at most eight of them, none past
    /// `total`).
    #[inline(always)]
    fn draw(&mut self, row: &Row, avx: Avx2, next: usize, total: usize) {
        let per_pixel = row.samples.count() as usize;
        self.len = (total - next).min(LANES);
        self.taken = 0;
        let mut px = [0f32; LANES];
        let entries = self.sampler.iter_mut().zip(&mut self.col).zip(&mut px);
        for (k, ((sampler, col), px)) in entries.take(self.len).enumerate() {
            *col = (next + k) / per_pixel;
            let index = row.samples.first() + ((next + k) % per_pixel) as u32;
            let x = row.x + *col as u32;
            let pixel = match self.pixel {
                Some((at, pixel)) if at == *col => pixel,
                _ => PixelSampler::new(row.seed, x, row.y),
            };
            self.pixel = Some((*col, pixel));
            *sampler = pixel.sample(index);
            *px = x as f32;
        }
        let c = sampler::lanes::groups(avx, &self.sampler, &[0; LANES]);
        let pinhole = row.camera.pinhole_directions(
            avx,
            avx.load(&px),
            avx.splat(row.y as f32),
            avx.load(&c.dims[0]),
            avx.load(&c.dims[1]),
        );
        if let Some(dir) = pinhole {
            dir.store(&mut self.dir);
            let org = row.camera.origin();
            for axis in 0..3 {
                avx.splat(org[axis]).store(&mut self.org[axis]);
            }
            avx.splat(f32::INFINITY).store(&mut self.tmax);
            return;
        }
        for k in 0..self.len {
            let g = c.lane(k);
            let x = row.x + self.col[k] as u32;
            let (org, dir, tmax) =
                row.camera
                    .ray(x, row.y, Vec2::new(g[0], g[1]), Vec2::new(g[2], g[3]));
            for axis in 0..3 {
                self.org[axis][k] = org[axis];
                self.dir[axis][k] = dir[axis];
            }
            self.tmax[k] = tmax;
        }
    }

    /// Entry `k`'s ray: origin, direction, tmax.
    #[inline(always)]
    fn ray(&self, k: usize) -> (Vec3, Vec3, f32) {
        let at = |v: &[[f32; LANES]; 3]| Vec3::new(v[0][k], v[1][k], v[2][k]);
        (at(&self.org), at(&self.dir), self.tmax[k])
    }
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
    let sampler = Sampler::new(settings.seed, x, y, index);
    trace_sample(
        SseNodes,
        scene,
        &Params::new(settings),
        &camera,
        (x, y),
        &sampler,
        &mut 0,
        &mut scene.geometry.scratch(),
    )
    .to_array()
}

/// One sample of pixel `(x, y)`: its camera ray (sample group 0) and the
/// radiance along it.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn trace_sample(
    test: impl NodeTest,
    scene: &Scene,
    params: &Params,
    camera: &Camera,
    (x, y): (u32, u32),
    sampler: &Sampler,
    rays: &mut u64,
    scratch: &mut Scratch,
) -> Vec3 {
    let c = sampler.group(0);
    let (org, dir, tmax) = camera.ray(x, y, Vec2::new(c[0], c[1]), Vec2::new(c[2], c[3]));
    radiance(test, scene, params, org, dir, tmax, sampler, rays, scratch)
}

// Workers share one compiled scene across threads.
const _: () = {
    const fn is_send_sync<T: Send + Sync>() {}
    is_send_sync::<Scene>();
};

#[cfg(all(test, target_arch = "x86_64"))]
mod tests {
    use super::*;
    use crate::scene::{LightDesc, MaterialDesc, SceneDesc, ShapeDesc};
    use crate::settings::{IntegratorKind, RectLightSampling};

    /// Every pixel of a `width × height` image through one compiled copy.
    fn render_rows(
        scene: &Scene,
        settings: &RenderSettings,
        copy: impl Fn(&Row, &mut [PixelSums]) -> u64,
    ) -> (Vec<PixelSums>, u64) {
        let camera = Camera::new(&scene.camera, settings.width, settings.height);
        let params = Params::new(settings);
        let mut pixels = vec![PixelSums::default(); (settings.width * settings.height) as usize];
        let mut rays = 0;
        for (y, out) in pixels.chunks_mut(settings.width as usize).enumerate() {
            let row = Row {
                scene,
                params: &params,
                camera: &camera,
                seed: settings.seed,
                x: 0,
                y: y as u32,
                samples: SampleRange::new(0, 8).unwrap(),
            };
            rays += copy(&row, out);
        }
        (pixels, rays)
    }

    #[test]
    fn the_tree_walking_copies_of_the_render_loop_give_the_portable_bits() {
        // The scalar loop is what scenes too big for packets run, and
        // their trees are walked once they outgrow the caches (forced here).
        let Some(avx2) = Avx2Nodes::detect() else {
            eprintln!("no AVX2 on this CPU: that copy never runs here, nothing to compare");
            return;
        };
        for name in ["cornell-seed", "cornell-box"] {
            let mut scene = Scene::build(&SceneDesc::builtin(name).unwrap()).unwrap();
            scene.geometry.walk_as_large();
            let settings = RenderSettings {
                seed: 5,
                rr_depth: 1,
                ..RenderSettings::new(20, 16)
            };
            let portable = render_rows(&scene, &settings, |row, out| {
                row.render_portable(SseNodes, out)
            });
            // SAFETY: the CPU has the features (`Avx2Nodes::detect` says so).
            let wide = render_rows(&scene, &settings, |row, out| unsafe {
                row.render_avx2_tree(avx2, out)
            });
            assert!(portable.1 > 0);
            assert_eq!(portable, wide, "{name}");
        }
    }

    #[test]
    fn every_compiled_copy_of_the_render_loop_gives_the_portable_bits() {
        assert!(
            cpu_is_x86_64_v2(),
            "this test needs an x86-64-v2 CPU to run the copy it checks"
        );
        // Diffuse, glass, a rough metal, an area and a point light.
        let mut desc = SceneDesc::builtin("cornell-seed").unwrap();
        desc.materials.insert(
            "glass".into(),
            MaterialDesc::Dielectric {
                ior: 1.5,
                roughness: 0.0,
            },
        );
        desc.materials.insert(
            "metal".into(),
            MaterialDesc::Conductor {
                eta: [0.2, 0.9, 1.1],
                k: [3.9, 2.4, 2.2],
                roughness: 0.3,
            },
        );
        for shape in &mut desc.shapes {
            match shape {
                ShapeDesc::Sphere { material, .. } => *material = "glass".into(),
                ShapeDesc::Cube { material, .. } => *material = "metal".into(),
                _ => {}
            }
        }
        // Lights of every kind the lanes' shadow rays handle: at a point,
        // on a surface, at infinity.
        let mut lit = SceneDesc::builtin("cornell-seed").unwrap();
        lit.lights.extend([
            LightDesc::Distant {
                direction: [0.3, -1.0, 0.2],
                irradiance: [0.5, 0.4, 0.3],
            },
            LightDesc::Spot {
                position: [0.0, 1.5, 0.5],
                direction: [0.1, -1.0, 0.0],
                intensity: [2.0, 2.0, 2.0],
                inner_angle_degrees: 20.0,
                outer_angle_degrees: 35.0,
            },
            LightDesc::Environment {
                radiance: [0.1, 0.2, 0.3],
            },
        ]);
        let cases = [
            (
                SceneDesc::builtin("cornell-box").unwrap(),
                IntegratorKind::ALL.to_vec(),
            ),
            (desc, vec![IntegratorKind::Path]),
            (lit, IntegratorKind::ALL.to_vec()),
        ];
        for (desc, integrators) in cases {
            let scene = Scene::build(&desc).unwrap();
            // Rectangle lights sampled by solid angle (where it pays) and by area.
            let modes = [RectLightSampling::SolidAngle, RectLightSampling::Area];
            for (integrator, rect) in integrators.iter().flat_map(|&i| modes.map(|m| (i, m))) {
                // Roulette from the first bounce, so that it decides paths.
                let settings = RenderSettings {
                    seed: 3,
                    integrator,
                    rr_depth: 1,
                    rect_light_sampling: rect,
                    ..RenderSettings::new(24, 20)
                };
                let portable = render_rows(&scene, &settings, |row, out| {
                    row.render_portable(SseNodes, out)
                });
                // SAFETY: the CPU has the features (asserted above).
                let v2 = render_rows(&scene, &settings, |row, out| unsafe {
                    row.render_x86_64_v2(out)
                });
                assert!(portable.1 > 0);
                assert_eq!(portable, v2);
                // Both scenes are small enough for packets; rays counted alike too.
                let flat = scene
                    .geometry
                    .flat()
                    .expect("a flat list for the Cornell box");
                // (On a CPU without AVX2 that copy never runs, so there is
                // nothing to compare.)
                if let Some(avx) = crate::packet::tests::avx2_or_say_why_not() {
                    // With and without the AVX-512 packet tests, where the CPU has them.
                    for avx in [avx, avx.without_avx512()] {
                        // SAFETY: the CPU has the features (the token says so).
                        let packets = render_rows(&scene, &settings, |row, out| unsafe {
                            row.render_avx2(flat, avx, out)
                        });
                        assert_eq!(portable, packets, "{integrator:?}, {rect:?}");
                    }
                }
            }
        }
    }
}
