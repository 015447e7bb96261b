//! The unidirectional path tracer (Kajiya 1986) with next-event estimation
//! and multiple importance sampling (Veach 1997, ch. 9; pbrt-v4 §13.4).
//!
//! Path vertices are counted in Mitsuba's convention: the camera ray is
//! segment 1, so `max_depth = 1` sees only emitters and `max_depth = 2` is
//! direct lighting. Russian roulette starts once `rr_depth` scattering
//! events have happened, with survival q = min(max(β)·η², 0.95) and β /= q:
//! unbiased, since E[β·[survive]/q] = β.
//!
//! Sample dimensions come in groups of four (one Sobol point each): group 0
//! is the pixel position (2) and lens (2); vertex v uses groups 1 + 2v
//! (light position 2, BSDF direction 2) and 2 + 2v (light choice, BSDF
//! lobe, two spare). Russian roulette at vertex v reads the sample's
//! unstratified number v ([`Sampler::hashed`]).

use glam::{Vec2, Vec3, Vec3A};

use super::{Params, Strategy};
use crate::bsdf::Material;
use crate::bvh::{Hit, NodeTest, Scratch};
use crate::light::LightSample;
use crate::sampler::Sampler;
use crate::sampling::{Frame, power_heuristic};
use crate::scene::Scene;
use crate::shape::{NO_ATTRIBUTES, NO_LIGHT, Primitive, Shape};

#[cfg(target_arch = "x86_64")]
mod lanes;
#[cfg(target_arch = "x86_64")]
pub(crate) use lanes::step_lanes;

/// The random numbers one path vertex consumes: group 1 + 2v (light
/// position, BSDF direction) at once, group 2 + 2v (light choice, BSDF
/// lobe) only when something reads it. With one light and a single-lobe
/// material — a Cornell-box path — nothing does, and that group was ~10 %
/// of a sample's time. A group's values are a pure function of (seed,
/// pixel, sample, group), so computing it or not changes no number that is
/// read.
struct VertexSamples {
    sampler: Sampler,
    vertex: u32,
    light: Vec2,
    bsdf: Vec2,
    /// Not a `OnceCell`: its initialisation is `#[cold]`, so it stayed out
    /// of line, compiled for the baseline CPU rather than the render loop's
    /// x86-64-v2 copy.
    second: std::cell::Cell<Option<[f32; 4]>>,
    /// `cosine_hemisphere(bsdf)`, where the driver computed it (for a
    /// diffuse BSDF's sample).
    cosine: Option<Vec3>,
}

impl VertexSamples {
    #[inline]
    fn new(sampler: Sampler, vertex: u32) -> VertexSamples {
        VertexSamples::given(sampler, vertex, sampler.group(1 + 2 * vertex), None, None)
    }

    /// The same values, drawn by the caller: `first` is group 1 + 2v,
    /// `second` group 2 + 2v if drawn, `cosine` the cosine-hemisphere
    /// direction of `first`'s BSDF pair if computed.
    #[inline(always)]
    fn given(
        sampler: Sampler,
        vertex: u32,
        first: [f32; 4],
        second: Option<[f32; 4]>,
        cosine: Option<Vec3>,
    ) -> Self {
        VertexSamples {
            sampler,
            vertex,
            light: Vec2::new(first[0], first[1]),
            bsdf: Vec2::new(first[2], first[3]),
            second: std::cell::Cell::new(second),
            cosine,
        }
    }

    #[inline(always)]
    fn second(&self) -> [f32; 4] {
        if let Some(values) = self.second.get() {
            return values;
        }
        let values = self.sampler.group(2 + 2 * self.vertex);
        self.second.set(Some(values));
        values
    }

    #[inline(always)]
    fn light_choice(&self) -> f32 {
        self.second()[0]
    }

    #[inline(always)]
    fn lobe(&self) -> f32 {
        self.second()[1]
    }

    /// Not part of a group: see [`Sampler::hashed`].
    #[inline(always)]
    fn roulette(&self) -> f32 {
        self.sampler.hashed(self.vertex)
    }
}

/// `VertexSamples::vertex` of samples not yet given (a debugging aid).
#[cfg(target_arch = "x86_64")]
const UNDRAWN: u32 = u32::MAX;

/// Offset that keeps a spawned ray from re-hitting its own surface,
/// relative to the magnitude of the coordinates.
#[inline]
fn spawn_origin(p: Vec3, n: Vec3, dir: Vec3) -> Vec3 {
    let eps = 1e-4 * (1.0 + p.abs().max_element());
    if dir.dot(n) >= 0.0 {
        p + n * eps
    } else {
        p - n * eps
    }
}

/// The surface point and geometric normal of a hit.
#[inline(always)]
fn surface(prim: &Primitive, t: f32, b1: f32, b2: f32, org: Vec3, dir: Vec3) -> (Vec3, Vec3) {
    // Each arm's result goes through a 16-byte `Vec3A` (the same numbers):
    // with `Vec3`s, LLVM merged the arms through the stack in 4-byte stores
    // that an 8-byte load then read back, a store-forwarding stall (9 % of
    // the packet loop's samples, at the load).
    let (p, n) = match prim.shape {
        Shape::Triangle(tri) => {
            let p = (1.0 - b1 - b2) * tri.p[0] + b1 * tri.p[1] + b2 * tri.p[2];
            (Vec3A::from(p), Vec3A::from(tri.n))
        }
        Shape::Parallelogram(q) => {
            // Back onto the plane: the hit distance carries rounding error.
            let p = org + t * dir;
            (
                Vec3A::from(p - q.n * q.n.dot(p - q.corner)),
                Vec3A::from(q.n),
            )
        }
        Shape::Sphere(s) => {
            let n = (org + t * dir - s.center).normalize();
            // Re-project onto the surface: the hit distance carries rounding error.
            (Vec3A::from(s.center + n * s.radius), Vec3A::from(n))
        }
    };
    (Vec3::from(p), Vec3::from(n))
}

/// Texture coordinates on the unit sphere: u the longitude about +y from
/// +x (towards +z), v = 1 at the +y pole and 0 at the −y pole.
#[inline]
fn sphere_uv(d: Vec3) -> Vec2 {
    let phi = libm::atan2f(d.z, d.x);
    let u = phi / std::f32::consts::TAU;
    let u = if u < 0.0 { u + 1.0 } else { u };
    let v = 1.0 - libm::acosf(d.y.clamp(-1.0, 1.0)) * std::f32::consts::FRAC_1_PI;
    Vec2::new(u, v)
}

/// What a primitive with attributes (`prim.attributes` set) is at a hit:
/// its material with textures applied, and
/// the shading normal its BSDF is evaluated about — interpolated where the
/// triangle has normals and the viewer (`wo`, world, pointing away) is on
/// the same side of it as of the geometric normal `ng`; `None` means `ng`.
#[inline]
fn shade(
    scene: &Scene,
    prim: &Primitive,
    // The hit's surface parameters (`Hit::b1`, `Hit::b2`).
    (b1, b2): (f32, f32),
    p: Vec3,
    ng: Vec3,
    wo: Vec3,
) -> (Material, Option<Vec3>) {
    let mut mat = scene.materials[prim.material as usize];
    let attributes = &scene.attributes[prim.attributes as usize];
    let b0 = 1.0 - b1 - b2;
    if let Some(texture) = scene.albedo_textures[prim.material as usize] {
        let uv = match prim.shape {
            Shape::Triangle(_) => attributes
                .uvs
                .map_or(Vec2::ZERO, |uv| b0 * uv[0] + b1 * uv[1] + b2 * uv[2]),
            // (u, v) across the quad: corner 0 → 1 is u, corner 0 → 3 is v.
            Shape::Parallelogram(_) => Vec2::new(b1, b2),
            Shape::Sphere(s) => sphere_uv((p - s.center) / s.radius),
        };
        if let Material::Diffuse(d) = &mut mat {
            d.albedo *= scene.textures[texture as usize].lookup(uv);
        }
    }
    let shading_normal = attributes.normals.and_then(|ns| {
        let s = (b0 * ns[0] + b1 * ns[1] + b2 * ns[2]).normalize_or_zero();
        (s.dot(wo) * ng.dot(wo) > 0.0).then_some(s)
    });
    (mat, shading_normal)
}

/// A shadow ray a path asks for: where the light-sampling estimate of
/// direct light at its vertex goes once nothing blocks the segment.
#[derive(Clone, Copy, Debug)]
pub(crate) struct ShadowRay {
    pub org: Vec3,
    pub dir: Vec3,
    pub tmax: f32,
    /// β · f · Lᵢ · |cos θ| · w / p: what reaches the camera if unblocked.
    contribution: Vec3,
}

/// A light chosen and sampled from `p` for next-event estimation, with
/// the probability of the choice; `None` where the sample contributes
/// nothing (no light, a zero or invalid density, no radiance).
#[inline(always)]
fn sample_light(
    scene: &Scene,
    params: &Params,
    p: Vec3,
    u: &VertexSamples,
) -> Option<(LightSample, f32)> {
    let (index, pmf) = choose_light(scene, params, u)?;
    let ls = scene.lights[index as usize].sample(p, u.light, params.rect)?;
    usable(&ls).then_some((ls, pmf))
}

/// The light next-event estimation samples at a vertex, and the
/// probability of the choice.
#[inline(always)]
fn choose_light(scene: &Scene, params: &Params, u: &VertexSamples) -> Option<(u32, f32)> {
    let choice = if params.strategy == Strategy::Bsdf {
        &scene.delta_light_choice
    } else {
        &scene.light_choice
    };
    choice.sample_with(|| u.light_choice())
}

/// Whether a light sample can contribute: radiance, a positive density, a
/// finite direction.
#[inline(always)]
fn usable(ls: &LightSample) -> bool {
    !(ls.li.max_element() <= 0.0 || ls.pdf.is_nan() || ls.pdf <= 0.0 || !ls.wi.is_finite())
}

/// One light-sampling estimate of direct light at a vertex (`wo` local),
/// without its visibility: the shadow ray that decides it and its value
/// times `beta`, or `None` where the estimate is zero whatever the ray finds.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn sample_direct(
    scene: &Scene,
    params: &Params,
    mat: &Material,
    frame: &Frame,
    // The geometric normal when the frame is about a shading normal.
    ng: Option<Vec3>,
    p: Vec3,
    wo: Vec3,
    u: &VertexSamples,
    beta: Vec3,
) -> Option<ShadowRay> {
    let (ls, pmf) = sample_light(scene, params, p, u)?;
    let wi = frame.to_local(ls.wi);
    // With a shading normal, the geometric normal still decides whether
    // light arrives from the side the BSDF lobe is on; otherwise light
    // would leak through the surface (Veach 1997, §5.3).
    if let Some(ng) = ng
        && ls.wi.dot(ng) * wi.z <= 0.0
    {
        return None;
    }
    let f = mat.eval(wo, wi);
    if f.max_element() <= 0.0 {
        return None;
    }
    // The shadow ray runs between the two surfaces, each end pulled off its
    // surface along its normal: otherwise, at grazing angles, rounding lets
    // the ray hit the light itself just before the sampled point and light
    // near the emitter's plane is lost (a bias of several per cent seen on
    // the Cornell box's walls just below the light).
    let origin = spawn_origin(p, ng.unwrap_or(frame.n), ls.wi);
    let (shadow_dir, tmax) = if ls.dist.is_finite() {
        let target = p + ls.wi * ls.dist;
        let target = if ls.n == Vec3::ZERO {
            target
        } else {
            spawn_origin(target, ls.n, -ls.wi)
        };
        let d = target - origin;
        let len = d.length();
        if len.is_nan() || len <= 0.0 {
            return None;
        }
        (d / len, len * (1.0 - 1e-4))
    } else {
        (ls.wi, f32::INFINITY)
    };
    let light_pdf = pmf * ls.pdf;
    let weight = if ls.delta || params.strategy != Strategy::Mis {
        1.0
    } else {
        power_heuristic(light_pdf, mat.pdf(wo, wi))
    };
    Some(ShadowRay {
        org: origin,
        dir: shadow_dir,
        tmax,
        contribution: beta * (f * ls.li * (wi.z.abs() * weight / light_pdf)),
    })
}

/// A path in flight: what the path loop keeps from one ray to the next,
/// so that a driver can trace the rays of several paths together
/// ([`crate::render`]'s packets) or one path's rays one by one
/// ([`radiance`]). Either way a path computes the same numbers in the same
/// order, so its radiance does not depend on how its rays were traced.
pub(crate) struct Path {
    l: Vec3,
    beta: Vec3,
    eta_scale: f32,
    /// State of the previous vertex, for MIS on emitters a BSDF sample hits.
    specular: bool,
    prev_pdf: f32,
    prev_p: Vec3,
    /// Segments traced, including the current ray.
    depth: u32,
    /// Scattering vertices so far.
    vertex: u32,
    last_segment: bool,
    /// The ray to trace next: `org + t·dir`, t in (0, tmax).
    org: Vec3,
    dir: Vec3,
    tmax: f32,
    /// The samples of the vertex that ray reaches, drawn before it is
    /// traced although the path may end there: they depend on nothing the
    /// traversal computes, so the CPU overlaps them with its long
    /// dependency chain (+4 % samples/s on the Cornell box for +1.8 %
    /// instructions, the groups of paths that end).
    u: VertexSamples,
}

impl Path {
    /// Adds the emission of light `light` that this segment's ray (BSDF
    /// sampled) reaches at distance `dist` (normal `n`; for lights at
    /// infinity ∞ and zero), weighed against light sampling by the power
    /// heuristic (Veach 1997, §9.2) where MIS applies. The light's pdf is
    /// computed only there, inline: as a closure it was not inlined, and
    /// its reference to the captured normal kept the normal in memory,
    /// where the lane step's reads stalled on store forwarding.
    #[inline(always)]
    fn add_emission(&mut self, scene: &Scene, params: &Params, light: u32, dist: f32, n: Vec3) {
        let emitter = &scene.lights[light as usize];
        let w = match params.strategy {
            Strategy::Bsdf => 1.0,
            Strategy::Nee => {
                if self.specular {
                    1.0
                } else {
                    0.0
                }
            }
            Strategy::Mis => {
                if self.specular {
                    1.0
                } else {
                    let light_pdf = scene.light_choice.pmf(light)
                        * emitter.pdf(self.prev_p, self.dir, dist, n, params.rect);
                    power_heuristic(self.prev_pdf, light_pdf)
                }
            }
        };
        self.l += self.beta * emitter.radiance(self.dir) * w;
    }

    /// A path starting with the camera ray `org + t·dir`, t < `tmax` (the
    /// far clipping distance), drawing its numbers from `sampler`.
    #[inline(always)]
    pub(crate) fn new(org: Vec3, dir: Vec3, tmax: f32, sampler: Sampler) -> Path {
        Path::new_with(org, dir, tmax, VertexSamples::new(sampler, 0))
    }

    /// As [`new`](Self::new), but the first vertex's samples are left to
    /// the driver ([`give_samples`](Self::give_samples)).
    #[cfg(target_arch = "x86_64")]
    #[inline(always)]
    pub(crate) fn new_undrawn(org: Vec3, dir: Vec3, tmax: f32, sampler: Sampler) -> Path {
        let mut path = Path::new_with(
            org,
            dir,
            tmax,
            VertexSamples::given(sampler, 0, [0.0; 4], None, None),
        );
        path.u.vertex = UNDRAWN;
        path
    }

    #[inline(always)]
    fn new_with(org: Vec3, dir: Vec3, tmax: f32, u: VertexSamples) -> Path {
        Path {
            l: Vec3::ZERO,
            beta: Vec3::ONE,
            eta_scale: 1.0,
            specular: true,
            prev_pdf: 0.0,
            prev_p: org,
            depth: 1,
            vertex: 0,
            last_segment: false,
            org,
            dir,
            tmax,
            u,
        }
    }

    /// The sampler and the sample groups (1 + 2v, 2 + 2v) of the vertex
    /// the next ray reaches, for a driver that draws them for several paths
    /// at once.
    #[cfg(target_arch = "x86_64")]
    #[inline(always)]
    pub(crate) fn next_groups(&self) -> (Sampler, [u32; 2]) {
        (self.u.sampler, [1 + 2 * self.vertex, 2 + 2 * self.vertex])
    }

    /// The groups [`next_groups`](Self::next_groups) names, drawn by the
    /// driver (`second` may be left to the path, which then draws it if it
    /// reads it), and `cosine_hemisphere` of `first`'s BSDF pair (dimensions
    /// 2 and 3). Call before each [`step_lanes`].
    #[cfg(target_arch = "x86_64")]
    #[inline(always)]
    pub(crate) fn give_samples(&mut self, first: [f32; 4], second: Option<[f32; 4]>, cosine: Vec3) {
        self.u = VertexSamples::given(self.u.sampler, self.vertex, first, second, Some(cosine));
    }

    /// The ray to trace next: origin, unit direction, tmax.
    #[inline(always)]
    pub(crate) fn ray(&self) -> (Vec3, Vec3, f32) {
        (self.org, self.dir, self.tmax)
    }

    /// Radiance gathered so far: the sample's value once the path is done.
    #[inline(always)]
    pub(crate) fn radiance(&self) -> Vec3 {
        // Every estimator is guarded (zero pdfs, grazing angles, degenerate
        // geometry); a non-finite value here is a bug, caught loudly in tests.
        debug_assert!(self.l.is_finite(), "non-finite radiance {}", self.l);
        self.l
    }

    /// Adds a shadow ray's contribution, once the driver found nothing
    /// blocking it. Call before the next [`step`](Self::step).
    #[inline(always)]
    pub(crate) fn unblocked(&mut self, shadow: &ShadowRay) {
        self.l += shadow.contribution;
    }

    /// Adds `contribution`: a shadow ray's ([`ShadowRay::contribution`])
    /// where nothing blocked it, else zero (which changes nothing).
    #[cfg(target_arch = "x86_64")]
    #[inline(always)]
    pub(crate) fn add_direct(&mut self, contribution: Vec3) {
        self.l += contribution;
    }

    /// Takes the hit of [`ray`](Self::ray): adds what it sees, samples the
    /// light (the shadow ray returned, if any) and the BSDF (the next ray).
    /// Returns whether the path goes on.
    #[inline(always)]
    pub(crate) fn step(
        &mut self,
        scene: &Scene,
        params: &Params,
        hit: Option<Hit>,
    ) -> (Option<ShadowRay>, bool) {
        match self.arrive(scene, params, hit) {
            Some(at) => self.scatter::<true>(scene, params, &at),
            None => (None, false),
        }
    }

    /// The first half of a step: adds what the ray sees at `hit` (an
    /// emitter or the environment) and returns the vertex the path
    /// scatters at, or `None` where it ends there.
    #[inline(always)]
    fn arrive<'s>(
        &mut self,
        scene: &'s Scene,
        params: &Params,
        hit: Option<Hit>,
    ) -> Option<Arrival<'s>> {
        debug_assert_eq!(
            self.u.vertex, self.vertex,
            "the vertex's samples were not given"
        );
        let (org, dir) = (self.org, self.dir);
        let Some(hit) = hit else {
            if let Some(env) = scene.environment {
                self.add_emission(scene, params, env, f32::INFINITY, Vec3::ZERO);
            }
            return None;
        };
        let prim = &scene.geometry.primitives()[hit.prim as usize];
        let (p, n) = surface(prim, hit.t, hit.b1, hit.b2, org, dir);
        let front = dir.dot(n) < 0.0;
        if prim.light != NO_LIGHT && front {
            self.add_emission(scene, params, prim.light, hit.t, n);
        }
        if self.depth >= params.max_depth || self.last_segment {
            return None;
        }
        // (Shading changes a material's parameters, never its kind.)
        if scene.materials[prim.material as usize].one_sided() && !front {
            return None; // the back of a one-sided surface is a black absorber
        }
        Some(Arrival {
            prim,
            b1: hit.b1,
            b2: hit.b2,
            p,
            n,
        })
    }

    /// The second half of a step, at the vertex [`arrive`](Self::arrive)
    /// found: samples the light (the shadow ray returned, if any) and the
    /// BSDF (the next ray). Returns whether the path goes on. `DRAW` says
    /// whether it draws the next vertex's samples itself (else the driver
    /// gives them, [`give_samples`](Self::give_samples)).
    #[inline(always)]
    fn scatter<const DRAW: bool>(
        &mut self,
        scene: &Scene,
        params: &Params,
        at: &Arrival,
    ) -> (Option<ShadowRay>, bool) {
        let Arrival { prim, b1, b2, p, n } = *at;
        // Only primitives with attributes (or textured materials) need
        // shading work; the rest use their material as it is.
        let shaded;
        let (mat, shading_normal) = if prim.attributes == NO_ATTRIBUTES {
            (&scene.materials[prim.material as usize], None)
        } else {
            let (m, ns) = shade(scene, prim, (b1, b2), p, n, -self.dir);
            shaded = m;
            (&shaded, ns)
        };
        let frame = Frame::new(shading_normal.unwrap_or(n));
        let wo = frame.to_local(-self.dir);
        let u = &self.u;
        let mut shadow = None;
        if !mat.is_delta() {
            shadow = sample_direct(
                scene,
                params,
                mat,
                &frame,
                shading_normal.map(|_| n),
                p,
                wo,
                u,
                self.beta,
            );
            self.last_segment = params.first_vertex_only;
        }
        let Some(bs) = mat.sample_with(wo, || u.lobe(), u.bsdf, u.cosine) else {
            return (shadow, false);
        };
        self.beta *= bs.weight();
        if !self.beta.is_finite() || self.beta.max_element() <= 0.0 {
            return (shadow, false);
        }
        self.eta_scale *= bs.eta * bs.eta;
        self.specular = bs.delta;
        self.prev_pdf = bs.pdf;
        self.prev_p = p;
        self.vertex += 1;
        if self.vertex >= params.rr_depth {
            let q = (self.beta.max_element() * self.eta_scale).min(0.95);
            if u.roulette() >= q {
                return (shadow, false);
            }
            self.beta /= q;
        }
        let wi = frame.to_world(bs.wi);
        if shading_normal.is_some() && wi.dot(n) * bs.wi.z <= 0.0 {
            return (shadow, false); // sampled about the shading normal into the wrong geometric side
        }
        self.org = spawn_origin(p, n, wi);
        self.dir = wi.normalize();
        self.tmax = f32::INFINITY;
        self.depth += 1;
        if DRAW {
            self.u = VertexSamples::new(self.u.sampler, self.vertex);
        }
        (shadow, true)
    }
}

/// A vertex a path scatters at: the primitive its ray hit and where.
#[derive(Clone, Copy)]
struct Arrival<'s> {
    prim: &'s Primitive,
    /// The hit's surface parameters ([`Hit::b1`], [`Hit::b2`]): not the
    /// whole `Hit`, which LLVM copied with one 16-byte load of four 4-byte
    /// stores, a store-forwarding stall (6 % of the render's time).
    b1: f32,
    b2: f32,
    /// The surface point and geometric normal (see [`surface`]).
    p: Vec3,
    n: Vec3,
}

/// Radiance arriving at the camera along `org + t·dir`, t < `tmax` (the
/// far clipping distance), for one sample, its rays traced one by one.
/// `rays` counts the rays traced and `scratch` is the thread's traversal
/// stack; `test` is the node test for large trees of the caller's copy.
#[allow(clippy::too_many_arguments)]
// Inlined into each compiled copy of the render loop (see `render::Row`).
#[inline(always)]
pub(crate) fn radiance(
    test: impl NodeTest,
    scene: &Scene,
    params: &Params,
    org: Vec3,
    dir: Vec3,
    tmax: f32,
    sampler: &Sampler,
    rays: &mut u64,
    scratch: &mut Scratch,
) -> Vec3 {
    let mut path = Path::new(org, dir, tmax, *sampler);
    loop {
        *rays += 1;
        let (org, dir, tmax) = path.ray();
        let hit = scene.geometry.intersect_with(test, org, dir, tmax, scratch);
        let (shadow, more) = path.step(scene, params, hit);
        if let Some(s) = shadow {
            *rays += 1;
            if !scene
                .geometry
                .occluded_with(test, s.org, s.dir, s.tmax, scratch)
            {
                path.unblocked(&s);
            }
        }
        if !more {
            return path.radiance();
        }
    }
}
