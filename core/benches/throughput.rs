//! `cargo bench -p farm-core --bench throughput`: the core's speed figures.
//!
//! 1. cornell-box, 512×512, 64 spp, max_depth 8 (the Mitsuba comparison
//!    settings of `shared/bench/`): samples/s and rays/s on all threads.
//! 2. Procedural height fields of ~1k, 100k, 1M and 5M triangles: scene +
//!    BVH build time, resident memory per million triangles, closest-hit and
//!    shadow rays/s for coherent (camera-like) and incoherent
//!    (random-direction) rays in batches of 1M, on one thread and on all, and
//!    path-tracing samples/s. `bench/embree-rays.py` runs the same rays
//!    through Embree, and like it times the queries alone: the rays are
//!    made before the clock starts.
//!
//! Figures are printed, not asserted: timing goals live here, not in tests.
//! Set `BENCH_QUICK=1` for a smaller run, `BENCH_SIZES` for other meshes
//! (below), `BENCH_RAYS` for another batch size and `BENCH_REPEAT` for
//! another number of runs per ray query (the median is printed; 3, or 1
//! with `BENCH_QUICK`).

// A benchmark's inputs may take the platform's maths library (clippy.toml).
#![allow(clippy::disallowed_methods)]

use std::time::Instant;

use farm_core::scene::{CameraDesc, MaterialDesc, ShapeDesc};
use farm_core::{ImageJob, RenderSettings, Scene, SceneDesc};
use rayon::prelude::*;

fn cornell(quick: bool) {
    let scene = Scene::build(&SceneDesc::builtin("cornell-box").unwrap()).unwrap();
    let (size, spp) = if quick { (128, 16) } else { (512, 64) };
    let settings = RenderSettings::new(size, size);
    let job = ImageJob {
        spp,
        pass_spp: spp,
        tile_size: 64,
    };
    let start = Instant::now();
    let (_, stats) = farm_core::render_image(&scene, &settings, &job, &|_, _| {});
    let secs = start.elapsed().as_secs_f64();
    println!(
        "cornell-box {size}x{size} {spp} spp max_depth 8: {secs:.2} s, {:.3} M samples/s, {:.2} M rays/s ({} threads)",
        stats.samples as f64 / secs / 1e6,
        stats.rays as f64 / secs / 1e6,
        rayon::current_num_threads()
    );
}

/// A wavy height field of `2·n²` triangles over [−1, 1]².
fn height_field(n: usize) -> SceneDesc {
    let mut positions = Vec::with_capacity((n + 1) * (n + 1));
    for j in 0..=n {
        for i in 0..=n {
            let (x, z) = (
                i as f32 / n as f32 * 2.0 - 1.0,
                j as f32 / n as f32 * 2.0 - 1.0,
            );
            let y = 0.1 * (7.0 * x).sin() * (5.0 * z).cos() + 0.03 * (31.0 * x + 17.0 * z).sin();
            positions.push([x, y, z]);
        }
    }
    let mut triangles = Vec::with_capacity(2 * n * n);
    for j in 0..n {
        for i in 0..n {
            let a = (j * (n + 1) + i) as u32;
            let (b, c, d) = (a + 1, a + (n + 1) as u32, a + (n + 2) as u32);
            triangles.push([a, c, b]);
            triangles.push([b, c, d]);
        }
    }
    let mut desc = SceneDesc::builtin("furnace").unwrap();
    desc.camera = CameraDesc::pinhole([0.0, 2.0, 2.0], [0.0, 0.0, 0.0], 50.0);
    desc.materials
        .insert("white".into(), MaterialDesc::Diffuse { albedo: [0.5; 3] });
    desc.shapes = vec![ShapeDesc::Mesh {
        normals: None,
        uvs: None,
        positions,
        triangles,
        material: "white".into(),
        emission: None,
        transform: None,
    }];
    desc
}

fn hash(i: u64) -> f32 {
    let mut z = i.wrapping_mul(0x9e3779b97f4a7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58476d1ce4e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d049bb133111eb);
    ((z ^ (z >> 31)) >> 40) as f32 / (1u64 << 24) as f32
}

/// Resident set size of this process in bytes (Linux), for memory per triangle.
fn rss_bytes() -> Option<u64> {
    let statm = std::fs::read_to_string("/proc/self/statm").ok()?;
    let pages: u64 = statm.split_whitespace().nth(1)?.parse().ok()?;
    Some(pages * 4096)
}

/// A ray's origin and direction.
type Ray = ([f32; 3], [f32; 3]);
/// A shadow ray's origin, direction and extent.
type ShadowRay = ([f32; 3], [f32; 3], f32);
type RayGen<'a> = &'a (dyn Fn(u64, u64) -> Ray + Sync);

/// Coherent rays: a pinhole grid looking down at the field (`bench/embree-rays.py` makes the same).
fn coherent(i: u64, rays: u64) -> Ray {
    let side = (rays as f64).sqrt() as u64;
    let (u, v) = (
        (i % side) as f32 / side as f32,
        (i / side) as f32 / side as f32,
    );
    ([0.0f32, 2.0, 2.0], [u * 1.6 - 0.8, -1.0, v * 1.6 - 1.8])
}

/// Incoherent rays: origins on the surface's bounding slab, directions uniform on the sphere.
fn incoherent(i: u64, _rays: u64) -> Ray {
    let (z, phi) = (
        1.0 - 2.0 * hash(4 * i),
        2.0 * std::f32::consts::PI * hash(4 * i + 1),
    );
    let r = (1.0 - z * z).max(0.0).sqrt();
    (
        [
            hash(4 * i + 2) * 2.0 - 1.0,
            0.15,
            hash(4 * i + 3) * 2.0 - 1.0,
        ],
        [r * phi.cos(), z, r * phi.sin()],
    )
}

/// The hits among `rays` (origin, direction) cast in batches through
/// `RayQuery::intersect_many`, or with `shadow` among `shadow_rays` (the
/// same with an extent) through `occluded_many`.
fn batches(scene: &Scene, rays: &[Ray], shadow_rays: &[ShadowRay], shadow: bool) -> usize {
    const BATCH: usize = 4096;
    if shadow {
        shadow_rays
            .par_chunks(BATCH)
            .map_init(
                || (scene.ray_query(), Vec::new()),
                |(q, blocked), batch| {
                    blocked.resize(batch.len(), false);
                    q.occluded_many(batch, blocked);
                    blocked.iter().filter(|&&b| b).count()
                },
            )
            .sum()
    } else {
        rays.par_chunks(BATCH)
            .map_init(
                || (scene.ray_query(), Vec::new()),
                |(q, hits), batch| {
                    hits.resize(batch.len(), None);
                    q.intersect_many(batch, hits);
                    hits.iter().filter(|h| h.is_some()).count()
                },
            )
            .sum()
    }
}

/// Rays/s of closest-hit and shadow (any-hit, unbounded) queries on one
/// height field, coherent and incoherent, on each thread count.
fn mesh(n: usize, rays: u64, repeat: usize, threads: &[usize], render: bool) {
    let desc = height_field(n);
    let before = rss_bytes();
    let start = Instant::now();
    let scene = Scene::build(&desc).unwrap();
    let build = start.elapsed().as_secs_f64();
    let tris = scene.triangle_count();
    let mem = match (before, rss_bytes()) {
        (Some(b), Some(a)) if tris >= 100_000 => format!(
            ", {:.0} MB resident per million triangles",
            a.saturating_sub(b) as f64 / 1e6 / (tris as f64 / 1e6)
        ),
        _ => String::new(),
    };
    println!(
        "height field: {tris} triangles, scene + BVH build {build:.3} s ({} threads){mem}",
        rayon::current_num_threads()
    );
    for (name, make_ray) in [
        ("coherent", &coherent as RayGen),
        ("incoherent", &incoherent as RayGen),
    ] {
        // Made before the clock starts, as `bench/embree-rays.py` makes
        // Embree's: the figures are of the queries alone.
        let list: Vec<Ray> = (0..rays)
            .into_par_iter()
            .map(|i| make_ray(i, rays))
            .collect();
        let shadow_list: Vec<ShadowRay> =
            list.iter().map(|&(o, d)| (o, d, f32::INFINITY)).collect();
        for (query, many) in [
            ("closest hit", false),
            ("shadow", false),
            ("closest hit", true),
            ("shadow", true),
        ] {
            // One query per ray, or batches through the interleaving calls.
            let how = if many { " (batches of 4096)" } else { "" };
            let mut line = format!("  {query:11}, {name:10}{how}:");
            for &t in threads {
                let pool = rayon::ThreadPoolBuilder::new()
                    .num_threads(t)
                    .build()
                    .unwrap();
                // The median of `repeat` runs, as `bench/embree-rays.py`
                // reports Embree's.
                let mut times = Vec::new();
                let mut hits = 0;
                for _ in 0..repeat {
                    let start = Instant::now();
                    hits = pool.install(|| {
                        if many {
                            batches(&scene, &list, &shadow_list, query == "shadow")
                        } else {
                            list.par_iter()
                                .map_init(
                                    || scene.ray_query(),
                                    |q, &(o, d)| {
                                        if query == "shadow" {
                                            q.occluded(o, d, f32::INFINITY)
                                        } else {
                                            q.intersect(o, d).is_some()
                                        }
                                    },
                                )
                                .filter(|&hit| hit)
                                .count()
                        }
                    });
                    times.push(start.elapsed().as_secs_f64());
                }
                times.sort_by(f64::total_cmp);
                let rate = rays as f64 / times[times.len() / 2] / 1e6;
                line += &format!(
                    " {rate:.2} M rays/s on {t} thread(s) ({:.2} per thread, {:.0} % hit);",
                    rate / t as f64,
                    100.0 * hits as f64 / rays as f64
                );
            }
            println!("{}", line.trim_end_matches(';'));
        }
    }
    if render {
        let settings = RenderSettings::new(128, 128);
        let job = ImageJob {
            spp: 4,
            pass_spp: 4,
            tile_size: 64,
        };
        let start = Instant::now();
        let (_, stats) = farm_core::render_image(&scene, &settings, &job, &|_, _| {});
        let secs = start.elapsed().as_secs_f64();
        println!(
            "  path tracing 128x128 4 spp (diffuse field under a constant sky): {:.3} M samples/s, {:.2} M rays/s",
            stats.samples as f64 / secs / 1e6,
            stats.rays as f64 / secs / 1e6
        );
    }
}

fn main() {
    // `cargo bench` passes `--bench`; nothing else to parse.
    let quick = std::env::var_os("BENCH_QUICK").is_some();
    cornell(quick);
    let all = rayon::current_num_threads();
    let threads: Vec<usize> = if all > 1 { vec![1, all] } else { vec![1] };
    // Grid sizes n give 2n² triangles: ~1k, 100k, 1M, 5M; BENCH_SIZES
    // (comma-separated n) picks others, e.g. `BENCH_SIZES=708` for 1M only.
    let sizes: Vec<usize> = match std::env::var("BENCH_SIZES") {
        Ok(list) => list
            .split(',')
            .map(|n| {
                n.trim()
                    .parse()
                    .expect("BENCH_SIZES: comma-separated grid sizes")
            })
            .collect(),
        Err(_) if quick => vec![22, 224],
        Err(_) => vec![22, 224, 708, 1581],
    };
    let repeat = match std::env::var("BENCH_REPEAT") {
        Ok(n) => n.trim().parse().expect("BENCH_REPEAT: a number of runs"),
        Err(_) if quick => 1,
        Err(_) => 3,
    };
    for n in sizes {
        let rays = match std::env::var("BENCH_RAYS") {
            Ok(n) => n.trim().parse().expect("BENCH_RAYS: a number of rays"),
            Err(_) if quick => 200_000,
            Err(_) => 1_000_000,
        };
        mesh(n, rays, repeat, &threads, true);
    }
}
