//! `cargo bench -p farm-core --bench kernels --features kernels`: the hot
//! kernels one at a time, as nanoseconds per call on one thread — the
//! sampler, the triangle and parallelogram tests, BVH closest-hit and shadow queries on the
//! Cornell box (coherent camera-like and incoherent random rays), the same
//! rays in eight-ray packets against its flat primitive list, BSDF
//! sampling and next-event light sampling. Each runs the renderer's own
//! code (`farm_core::kernels` wraps it); inputs are precomputed so only the
//! kernel is timed. Figures are printed, not asserted.

// A benchmark's inputs may take the platform's maths library (clippy.toml).
#![allow(clippy::disallowed_methods)]

use std::hint::black_box;
use std::time::Instant;

use farm_core::kernels::{self, BsdfKind, PreparedParallelogram, PreparedTriangle};
use farm_core::{Scene, SceneDesc};

/// splitmix64 in [0, 1): benchmark inputs, not render samples.
struct Rng(u64);

impl Rng {
    fn f32(&mut self) -> f32 {
        self.0 = self.0.wrapping_add(0x9e3779b97f4a7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58476d1ce4e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d049bb133111eb);
        ((z ^ (z >> 31)) >> 40) as f32 / (1u64 << 24) as f32
    }
    fn unit_vector(&mut self) -> [f32; 3] {
        let z = 1.0 - 2.0 * self.f32();
        let r = (1.0 - z * z).max(0.0).sqrt();
        let phi = std::f32::consts::TAU * self.f32();
        [r * phi.cos(), r * phi.sin(), z]
    }
}

/// Times `f` over `inputs` (several rounds, best kept) and prints ns/call.
fn time<T>(name: &str, inputs: &[T], mut f: impl FnMut(&T) -> bool) {
    let mut best = f64::INFINITY;
    let mut hits = 0usize;
    for _ in 0..5 {
        hits = 0;
        let start = Instant::now();
        for x in inputs {
            hits += black_box(f(black_box(x))) as usize;
        }
        best = best.min(start.elapsed().as_secs_f64());
    }
    println!(
        "{name:<44} {:>8.1} ns/call   ({:.1} M/s, {:.0} % true)",
        best * 1e9 / inputs.len() as f64,
        inputs.len() as f64 / best / 1e6,
        100.0 * hits as f64 / inputs.len() as f64
    );
}

fn main() {
    let quick = std::env::var_os("BENCH_QUICK").is_some();
    let n = if quick { 100_000 } else { 1_000_000 };
    let mut rng = Rng(42);
    let scene = Scene::build(&SceneDesc::builtin("cornell-box").unwrap()).unwrap();

    let samples: Vec<(u32, u32, u32, u32)> = (0..n as u32)
        .map(|i| (i % 512, (i / 512) % 512, i % 64, i % 17))
        .collect();
    time(
        "sampler: one group (4 Sobol dimensions)",
        &samples,
        |&(x, y, i, g)| kernels::sampler_group(7, x, y, i, g)[0] < 0.5,
    );
    // The same groups eight at a time in AVX2 lanes (the packet loop's way;
    // the per-lane sampler set-up, a pixel hash per sample here, included).
    let mut best = f64::INFINITY;
    let mut below = None;
    for _ in 0..5 {
        let start = Instant::now();
        below = kernels::sampler_groups_lanes(black_box(&samples));
        best = best.min(start.elapsed().as_secs_f64());
    }
    match below {
        Some(below) => println!(
            "{:<44} {:>8.1} ns/call   ({:.1} M/s, {:.0} % true)",
            "sampler: one group, eight lanes (AVX2)",
            best * 1e9 / samples.len() as f64,
            samples.len() as f64 / best / 1e6,
            100.0 * below as f64 / samples.len() as f64
        ),
        None => println!("sampler: one group, eight lanes: needs AVX2"),
    }

    let tri = PreparedTriangle::new([[-1.0, -1.0, 0.0], [1.0, -1.0, 0.0], [0.0, 1.0, 0.0]]);
    let tri_rays: Vec<([f32; 3], [f32; 3])> = (0..n)
        .map(|_| {
            let target = [2.4 * rng.f32() - 1.2, 2.4 * rng.f32() - 1.2, 0.0];
            let org = [0.3, -0.2, 3.0];
            let d = [target[0] - org[0], target[1] - org[1], -3.0];
            (org, d)
        })
        .collect();
    time(
        "triangle: watertight test + shear set-up",
        &tri_rays,
        |(o, d)| kernels::triangle_hit(&tri, *o, *d).is_some(),
    );
    // The same rays at a parallelogram over the triangle's bounding square
    // (quads and cube faces are one such primitive each).
    let quad = PreparedParallelogram::new([-1.0, -1.0, 0.0], [2.0, 0.0, 0.0], [0.0, 2.0, 0.0]);
    time(
        "parallelogram: plane test + dual basis",
        &tri_rays,
        |(o, d)| kernels::parallelogram_hit(&quad, *o, *d).is_some(),
    );

    // Camera-like rays (one origin, a fan of directions) and incoherent
    // rays (random points inside the box, random directions).
    let coherent: Vec<([f32; 3], [f32; 3])> = (0..n)
        .map(|i| {
            let (x, y) = (
                (i % 1024) as f32 / 1024.0,
                (i / 1024 % 1024) as f32 / 1024.0,
            );
            ([0.0, 0.0, 3.9], [(x - 0.5) * 0.7, (0.5 - y) * 0.7, -1.0])
        })
        .collect();
    let incoherent: Vec<([f32; 3], [f32; 3])> = (0..n)
        .map(|_| {
            let p = [
                1.8 * rng.f32() - 0.9,
                1.8 * rng.f32() - 0.9,
                1.8 * rng.f32() - 0.9,
            ];
            (p, rng.unit_vector())
        })
        .collect();
    // Unit directions, as the renderer passes them.
    let unit = |rays: &[([f32; 3], [f32; 3])]| -> Vec<([f32; 3], [f32; 3])> {
        rays.iter()
            .map(|&(o, d)| {
                let len = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
                (o, d.map(|x| x / len))
            })
            .collect()
    };
    let (coherent_unit, incoherent_unit) = (unit(&coherent), unit(&incoherent));
    let mut q = scene.ray_query();
    time(
        "BVH closest hit, cornell-box, coherent",
        &coherent,
        |(o, d)| q.intersect(*o, *d).is_some(),
    );
    time(
        "BVH closest hit, cornell-box, incoherent",
        &incoherent,
        |(o, d)| q.intersect(*o, *d).is_some(),
    );
    time(
        "BVH shadow ray (t < 1), cornell-box, incoherent",
        &incoherent,
        |(o, d)| q.occluded(*o, *d, 1.0),
    );
    // Shadow rays as next-event estimation casts them: from points inside
    // the box to points on its ceiling light, stopping just short of it.
    let shadow: Vec<([f32; 3], [f32; 3], f32)> = (0..n)
        .map(|_| {
            let p = [
                1.8 * rng.f32() - 0.9,
                1.8 * rng.f32() - 0.9,
                1.8 * rng.f32() - 0.9,
            ];
            let q = [0.46 * rng.f32() - 0.23, 0.99, 0.38 * rng.f32() - 0.18];
            let d = [q[0] - p[0], q[1] - p[1], q[2] - p[2]];
            let len = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
            (p, d.map(|c| c / len), len * (1.0 - 1e-3))
        })
        .collect();
    let endless = |rays: &[([f32; 3], [f32; 3])]| -> Vec<([f32; 3], [f32; 3], f32)> {
        rays.iter().map(|&(o, d)| (o, d, f32::INFINITY)).collect()
    };
    let (coherent_packets, incoherent_packets) =
        (endless(&coherent_unit), endless(&incoherent_unit));
    for (copy, copy_name) in [
        (kernels::PacketCopy::Avx2, "AVX2"),
        (kernels::PacketCopy::Avx512, "AVX-512"),
    ] {
        for (name, rays, is_shadow) in [
            ("closest hit, coherent", &coherent_packets, false),
            ("closest hit, incoherent", &incoherent_packets, false),
            ("shadow ray to the light", &shadow, true),
        ] {
            let mut best = f64::INFINITY;
            let mut hits = None;
            for _ in 0..5 {
                let start = Instant::now();
                hits = kernels::packet_rays(&scene, black_box(rays), copy, is_shadow);
                best = best.min(start.elapsed().as_secs_f64());
            }
            let Some(hits) = hits else {
                println!("packet {name} ({copy_name}): not on this CPU");
                continue;
            };
            println!(
                "{:<44} {:>8.1} ns/ray    ({:.1} M/s, {:.0} % true)",
                format!("packet {name} ({copy_name})"),
                best * 1e9 / rays.len() as f64,
                rays.len() as f64 / best / 1e6,
                100.0 * hits as f64 / rays.len() as f64
            );
        }
    }

    let bsdf_inputs: Vec<([f32; 3], f32, [f32; 2])> = (0..n)
        .map(|_| {
            let mut w = rng.unit_vector();
            w[2] = w[2].abs().max(1e-3);
            (w, rng.f32(), [rng.f32(), rng.f32()])
        })
        .collect();
    for (name, kind) in [
        ("BSDF sample: diffuse", BsdfKind::Diffuse),
        (
            "BSDF sample: GGX conductor, roughness 0.3",
            BsdfKind::RoughConductor,
        ),
        ("BSDF sample: smooth glass", BsdfKind::Glass),
    ] {
        time(name, &bsdf_inputs, |(wo, uc, u)| {
            kernels::bsdf_sample(kind, *wo, *uc, *u).is_some()
        });
    }

    let light_inputs: Vec<([f32; 3], f32, [f32; 2])> = (0..n)
        .map(|_| {
            let p = [
                1.8 * rng.f32() - 0.9,
                1.8 * rng.f32() - 0.9,
                1.8 * rng.f32() - 0.9,
            ];
            (p, rng.f32(), [rng.f32(), rng.f32()])
        })
        .collect();
    time(
        "light sample (choice + point), cornell-box",
        &light_inputs,
        |(p, uc, u)| kernels::light_sample(&scene, *p, *uc, *u).is_some(),
    );
}
