//! The renderer's hot kernels behind a small public face, for
//! `cargo bench -p farm-core --bench kernels --features kernels` only: each
//! wraps one internal routine exactly as the integrator calls it, so the
//! benchmark times the real code. Not part of the supported API (compiled
//! only with the `kernels` feature).

use glam::{Vec2, Vec3};

use crate::bsdf::{Conductor, Dielectric, Diffuse, Material, microfacet::Ggx};
use crate::sampler::Sampler;
use crate::scene::Scene;
use crate::shape::{
    Parallelogram, RayShear, Triangle, intersect_parallelogram, intersect_triangle,
};

/// Four Sobol dimensions (one group) of sample `index` of pixel (x, y).
pub fn sampler_group(seed: u64, x: u32, y: u32, index: u32, group: u32) -> [f32; 4] {
    Sampler::new(seed, x, y, index).group(group)
}

/// The groups of `samples` (x, y, index, group; seed 7) eight at a time in
/// AVX2 lanes, as the packet loop draws them, in a copy compiled for AVX2;
/// returns how many first dimensions are below ½ (to keep the work).
/// `None` on a CPU without AVX2.
#[cfg(target_arch = "x86_64")]
pub fn sampler_groups_lanes(samples: &[(u32, u32, u32, u32)]) -> Option<usize> {
    use crate::packet::{Avx2, LANES};
    #[target_feature(enable = "sse3,ssse3,sse4.1,sse4.2,popcnt,avx,avx2")]
    fn run(avx: Avx2, samples: &[(u32, u32, u32, u32)]) -> usize {
        let mut below = 0;
        for chunk in samples.chunks(LANES) {
            let mut samplers = [Sampler::default(); LANES];
            let mut groups = [0; LANES];
            for (l, &(x, y, i, g)) in chunk.iter().enumerate() {
                (samplers[l], groups[l]) = (Sampler::new(7, x, y, i), g);
            }
            let out = std::hint::black_box(crate::sampler::lanes::groups(avx, &samplers, &groups));
            below += out.dims[0][..chunk.len()]
                .iter()
                .filter(|&&u| u < 0.5)
                .count();
        }
        below
    }
    let avx = Avx2::detect()?;
    // SAFETY: the CPU has the features (the token says so).
    Some(unsafe { run(avx, samples) })
}

/// Lanes need AVX2 (x86-64 only).
#[cfg(not(target_arch = "x86_64"))]
pub fn sampler_groups_lanes(_samples: &[(u32, u32, u32, u32)]) -> Option<usize> {
    None
}

/// A triangle prepared for [`triangle_hit`] (its geometric normal precomputed).
pub struct PreparedTriangle(Triangle);

impl PreparedTriangle {
    pub fn new(p: [[f32; 3]; 3]) -> PreparedTriangle {
        let p = p.map(Vec3::from);
        let n = (p[1] - p[0]).cross(p[2] - p[0]).normalize();
        PreparedTriangle(Triangle { p, n })
    }
}

/// The watertight ray/triangle test, including the per-ray shear set-up.
pub fn triangle_hit(t: &PreparedTriangle, org: [f32; 3], dir: [f32; 3]) -> Option<f32> {
    let ray = RayShear::new(org.into(), dir.into());
    intersect_triangle(&t.0, &ray, 0.0, f32::INFINITY).map(|h| h.0)
}

/// A parallelogram prepared for [`parallelogram_hit`] (normal and dual basis precomputed).
pub struct PreparedParallelogram(Parallelogram);

impl PreparedParallelogram {
    /// `corner + u·e1 + v·e2`, u, v ∈ [0, 1]; panics if degenerate.
    pub fn new(corner: [f32; 3], e1: [f32; 3], e2: [f32; 3]) -> PreparedParallelogram {
        PreparedParallelogram(
            Parallelogram::new(corner.into(), e1.into(), e2.into()).expect("not degenerate"),
        )
    }
}

/// The parallelogram test as the traversal calls it (`dir` need not be unit length).
pub fn parallelogram_hit(q: &PreparedParallelogram, org: [f32; 3], dir: [f32; 3]) -> Option<f32> {
    intersect_parallelogram(&q.0, org.into(), dir.into(), 0.0, f32::INFINITY).map(|h| h.0)
}

/// Which BSDF [`bsdf_sample`] draws from.
#[derive(Clone, Copy, Debug)]
pub enum BsdfKind {
    Diffuse,
    /// Gold-like GGX conductor of roughness 0.3.
    RoughConductor,
    /// Smooth glass of index 1.5.
    Glass,
}

/// One BSDF sample for outgoing direction `wo` (local frame, z = normal);
/// returns the sample's pdf.
pub fn bsdf_sample(kind: BsdfKind, wo: [f32; 3], uc: f32, u: [f32; 2]) -> Option<f32> {
    let m = match kind {
        BsdfKind::Diffuse => Material::Diffuse(Diffuse {
            albedo: Vec3::splat(0.8),
        }),
        BsdfKind::RoughConductor => Material::Conductor(Conductor {
            eta: Vec3::new(0.143, 0.374, 1.442),
            k: Vec3::new(3.983, 2.385, 1.603),
            ggx: Ggx::from_roughness(0.3),
        }),
        BsdfKind::Glass => Material::Dielectric(Dielectric {
            eta: 1.5,
            ggx: Ggx::from_roughness(0.0),
        }),
    };
    m.sample(Vec3::from(wo), uc, Vec2::from(u)).map(|s| s.pdf)
}

/// One next-event light sample from `p` as the path tracer draws it:
/// light choice ∝ power, then a point on that light. Returns the product
/// of the choice's probability and the sample's solid-angle pdf.
pub fn light_sample(scene: &Scene, p: [f32; 3], u_choice: f32, u: [f32; 2]) -> Option<f32> {
    let (index, pmf) = scene.light_choice.sample(u_choice)?;
    let s = scene.lights[index as usize].sample(p.into(), Vec2::from(u), Default::default())?;
    Some(pmf * s.pdf)
}

/// Which copy of the packet tests a kernel runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PacketCopy {
    /// Compiled for AVX2 (what CPUs without AVX-512 run).
    Avx2,
    /// Compiled for AVX-512 (what CPUs with it run).
    Avx512,
}

/// Rays (origin, unit direction, tmax) traced eight at a time against a
/// small scene's flat primitive list, closest hits (`shadow` false) or
/// occlusion (`shadow` true), in the chosen copy of the packet tests;
/// returns how many hit. `None` for a scene too large for a flat list or a
/// CPU without that copy's features.
#[cfg(target_arch = "x86_64")]
pub fn packet_rays(
    scene: &Scene,
    rays: &[([f32; 3], [f32; 3], f32)],
    copy: PacketCopy,
    shadow: bool,
) -> Option<usize> {
    use crate::packet::{Avx2, FlatGeometry, LANES, RayPacket};
    #[target_feature(enable = "sse3,ssse3,sse4.1,sse4.2,popcnt,avx,avx2")]
    fn run(
        flat: &FlatGeometry,
        avx: Avx2,
        rays: &[([f32; 3], [f32; 3], f32)],
        shadow: bool,
    ) -> usize {
        let mut hits = 0;
        for chunk in rays.chunks(LANES) {
            let mut packet = RayPacket::default();
            for (l, (o, d, tmax)) in chunk.iter().enumerate() {
                packet.set(l, Vec3::from(*o), Vec3::from(*d), *tmax);
            }
            if shadow {
                hits +=
                    std::hint::black_box(flat.occluded_packet(avx, &packet)).count_ones() as usize;
            } else {
                let h = std::hint::black_box(flat.closest_hits(avx, &packet));
                hits += (0..LANES).filter(|&l| h.get(l).is_some()).count();
            }
        }
        hits
    }
    let flat = scene.geometry.flat()?;
    let avx = Avx2::detect()?;
    let avx = match copy {
        PacketCopy::Avx2 => avx.without_avx512(),
        PacketCopy::Avx512 => avx.has_avx512().then_some(avx)?,
    };
    // SAFETY: the CPU has the features (the token says so).
    Some(unsafe { run(flat, avx, rays, shadow) })
}

/// Packets need AVX2 (x86-64 only).
#[cfg(not(target_arch = "x86_64"))]
pub fn packet_rays(
    _scene: &Scene,
    _rays: &[([f32; 3], [f32; 3], f32)],
    _copy: PacketCopy,
    _shadow: bool,
) -> Option<usize> {
    None
}
