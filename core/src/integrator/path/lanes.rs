//! Eight paths' steps at once, one path per AVX lane, for the render
//! loop's packets (`render::Row`).
//!
//! Where a path scatters at a diffuse surface without shading attributes
//! (every vertex of the Cornell box), the scatter half of its step — the
//! shading frame, the BSDF's value and density, the MIS weight, the shadow
//! ray, the BSDF sample, the throughput, Russian roulette and the next ray
//! — runs in lanes: [`Path::scatter`]'s IEEE operations in its order, both
//! sides of each of its branches computed and blended, so every lane gets
//! the bits of the path stepped alone. Point lights and rectangles are
//! sampled in lanes too ([`LaneLights`]). What the ray sees
//! ([`Path::arrive`]), the choice of light, the other lights (and
//! rectangles sampled in solid angle) and the other materials stay
//! scalar, lane by lane.

use std::f32::consts::FRAC_1_PI;

use glam::Vec3;

use super::{Arrival, Path, choose_light, usable};
use crate::bsdf::Material;
use crate::integrator::{Params, Strategy};
use crate::light::lanes::LaneLights;
use crate::packet::{Avx2, F8, F8x3, LANES, Lanes3, M8, PacketHits, RayPacket};
use crate::scene::Scene;
use crate::shape::NO_ATTRIBUTES;

/// What the lanes read, gathered from the paths scattering in them.
#[derive(Default)]
struct Gathered {
    /// The vertex: surface point, geometric normal, the ray's direction.
    p: Lanes3,
    n: Lanes3,
    dir: Lanes3,
    beta: Lanes3,
    eta_scale: [f32; LANES],
    albedo: Lanes3,
    /// The light sample (as [`super::sample_light`] draws it) and the
    /// choice's probability, in lanes where there is one.
    light_wi: Lanes3,
    light_dist: [f32; LANES],
    light_li: Lanes3,
    light_pdf: [f32; LANES],
    light_pmf: [f32; LANES],
    light_n: Lanes3,
    /// Roulette's number, in lanes where roulette is played.
    roulette: [f32; LANES],
}

/// Lane `l` of `v`.
#[inline(always)]
fn get3(v: &Lanes3, l: usize) -> Vec3 {
    Vec3::new(v[0][l], v[1][l], v[2][l])
}

/// Sets lane `l` of `v` to `x`.
#[inline(always)]
fn put3(v: &mut Lanes3, l: usize, x: Vec3) {
    (v[0][l], v[1][l], v[2][l]) = (x.x, x.y, x.z);
}

/// Steps the paths in `paths` (one per lane, `None` for an empty lane)
/// past the hits of their rays, `hits`, as [`Path::step`] would
/// one by one: `cosine` holds each lane's `cosine_hemisphere` of its BSDF
/// pair. Each path's next ray goes into `rays` and its shadow ray into
/// `shadows` (lanes emptied where there is none). Returns what each
/// shadow ray adds if unblocked, and the lanes that have one.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
pub(crate) fn step_lanes(
    avx: Avx2,
    scene: &Scene,
    params: &Params,
    mut paths: [Option<&mut Path>; LANES],
    hits: &PacketHits,
    cosine: &Lanes3,
    rays: &mut RayPacket,
    shadows: &mut RayPacket,
) -> (Lanes3, u32) {
    let mut direct = [[0f32; LANES]; 3];
    let mut has_shadow = 0u32;
    let mut g = Gathered::default();
    let mut lights = LaneLights::default();
    // The light each lane samples; lanes that sample it alone.
    let mut light_index = [0u32; LANES];
    let mut alone = 0u32;
    // Lanes scattering in lanes, and of them those playing roulette.
    let (mut fast, mut rr) = (0u32, 0u32);
    for (l, lane) in paths.iter_mut().enumerate() {
        let Some(path) = lane else { continue };
        let Some(at) = path.arrive(scene, params, hits.get(l)) else {
            rays.clear(l);
            shadows.clear(l);
            continue;
        };
        let Arrival { prim, p, n, .. } = at;
        let diffuse = match &scene.materials[prim.material as usize] {
            Material::Diffuse(d) if prim.attributes == NO_ATTRIBUTES => Some(d.albedo),
            _ => None,
        };
        let Some(albedo) = diffuse else {
            let (shadow, more) = path.scatter::<false>(scene, params, &at);
            match &shadow {
                Some(s) => {
                    shadows.set(l, s.org, s.dir, s.tmax);
                    put3(&mut direct, l, s.contribution);
                    has_shadow |= 1 << l;
                }
                None => shadows.clear(l),
            }
            if more {
                rays.set(l, path.org, path.dir, path.tmax);
            } else {
                rays.clear(l);
            }
            continue;
        };
        fast |= 1 << l;
        put3(&mut g.p, l, p);
        put3(&mut g.n, l, n);
        put3(&mut g.dir, l, path.dir);
        put3(&mut g.beta, l, path.beta);
        put3(&mut g.albedo, l, albedo);
        g.eta_scale[l] = path.eta_scale;
        // A diffuse BSDF is not a delta: light sampling applies, in lanes
        // where the lanes sample the light chosen.
        if let Some((index, pmf)) = choose_light(scene, params, &path.u) {
            g.light_pmf[l] = pmf;
            light_index[l] = index;
            if !lights.gather(l, &scene.lights[index as usize], path.u.light) {
                alone |= 1 << l;
            }
        }
        path.last_segment = params.first_vertex_only;
        // The vertex count after this vertex (see `Path::scatter`).
        if path.vertex + 1 >= params.rr_depth {
            rr |= 1 << l;
            g.roulette[l] = path.u.roulette();
        }
    }
    if fast == 0 {
        return (direct, has_shadow);
    }
    // The light samples: in lanes, then alone where the lanes leave them.
    let ls = lights.sample(avx, F8x3::load(avx, &g.p), params.rect);
    // `usable`.
    let zero = avx.splat(0.0);
    let usable_lanes = !ls.li.max_element().le(zero) & ls.pdf.gt(zero) & ls.wi.is_finite();
    let mut lit = (ls.valid & usable_lanes).bits();
    let mut delta = ls.delta.bits();
    ls.wi.store(&mut g.light_wi);
    ls.li.store(&mut g.light_li);
    ls.n.store(&mut g.light_n);
    ls.dist.store(&mut g.light_dist);
    ls.pdf.store(&mut g.light_pdf);
    if alone != 0 {
        // Scalar code follows (see `Avx2::zero_upper`).
        avx.zero_upper();
        for (l, lane) in paths.iter_mut().enumerate() {
            let Some(path) = lane else { continue };
            if alone >> l & 1 == 0 {
                continue;
            }
            let light = &scene.lights[light_index[l] as usize];
            let p = get3(&g.p, l);
            if let Some(ls) = light.sample(p, path.u.light, params.rect)
                && usable(&ls)
            {
                lit |= 1 << l;
                delta = delta & !(1 << l) | (ls.delta as u32) << l;
                put3(&mut g.light_wi, l, ls.wi);
                put3(&mut g.light_li, l, ls.li);
                put3(&mut g.light_n, l, ls.n);
                (g.light_dist[l], g.light_pdf[l]) = (ls.dist, ls.pdf);
            }
        }
    }
    let out = scatter_lanes(
        avx,
        params,
        &g,
        cosine,
        [avx.mask(fast), avx.mask(lit), avx.mask(delta), avx.mask(rr)],
    );
    // Back into the paths and packets.
    let fast_mask = avx.mask(fast);
    shadows.put(
        avx,
        fast_mask,
        out.shadow_org,
        out.shadow_dir,
        out.shadow.select(out.shadow_tmax, zero),
    );
    F8x3::select(fast_mask, out.contribution, F8x3::load(avx, &direct)).store(&mut direct);
    has_shadow |= out.shadow.bits() & fast;
    let inf = avx.splat(f32::INFINITY);
    rays.put(avx, fast_mask, out.org, out.dir, out.more.select(inf, zero));
    let (mut beta, mut org, mut dir) = ([[0f32; LANES]; 3], [[0f32; LANES]; 3], [[0f32; LANES]; 3]);
    out.beta.store(&mut beta);
    out.org.store(&mut org);
    out.dir.store(&mut dir);
    let mut bsdf_pdf = [0f32; LANES];
    out.bsdf_pdf.store(&mut bsdf_pdf);
    // Scalar code follows (see `Avx2::zero_upper`).
    avx.zero_upper();
    for (l, lane) in paths.iter_mut().enumerate() {
        let Some(path) = lane else { continue };
        if fast >> l & 1 == 0 {
            continue;
        }
        // Whether or not the path goes on: where it ends, nothing reads these.
        path.beta = get3(&beta, l);
        path.specular = false;
        path.prev_pdf = bsdf_pdf[l];
        path.prev_p = get3(&g.p, l);
        path.vertex += 1;
        path.org = get3(&org, l);
        path.dir = get3(&dir, l);
        path.tmax = f32::INFINITY;
        path.depth += 1;
    }
    (direct, has_shadow)
}

/// `spawn_origin(p, n, dir)` in lanes.
#[inline(always)]
fn spawn(avx: Avx2, p: F8x3, n: F8x3, dir: F8x3) -> F8x3 {
    let eps = avx.splat(1e-4) * (avx.splat(1.0) + p.abs().max_element());
    let ne = n.scale(eps);
    F8x3::select(dir.dot(n).ge(avx.splat(0.0)), p + ne, p - ne)
}

/// What [`scatter_lanes`] computes.
struct Scattered {
    /// Lanes with a shadow ray, and the ray.
    shadow: M8,
    shadow_org: F8x3,
    shadow_dir: F8x3,
    shadow_tmax: F8,
    /// What the shadow ray adds if unblocked.
    contribution: F8x3,
    /// Lanes whose path goes on, and its next ray.
    more: M8,
    org: F8x3,
    dir: F8x3,
    /// The path's throughput after the vertex, and the BSDF sample's density.
    beta: F8x3,
    bsdf_pdf: F8,
}

/// [`Path::scatter`] at a diffuse vertex, in lanes. `masks`: the lanes
/// scattering, those with a light sample, with a delta light's, playing
/// roulette.
#[inline(always)]
fn scatter_lanes(
    avx: Avx2,
    params: &Params,
    g: &Gathered,
    cosine: &Lanes3,
    [fast, lit, delta, rr]: [M8; 4],
) -> Scattered {
    let (zero, one) = (avx.splat(0.0), avx.splat(1.0));
    let (p, n) = (F8x3::load(avx, &g.p), F8x3::load(avx, &g.n));
    let (dir, beta) = (F8x3::load(avx, &g.dir), F8x3::load(avx, &g.beta));
    // `Frame::new(n)` (Duff et al. 2017).
    let sign = n.z().sign();
    let a = avx.splat(-1.0) / (sign + n.z());
    let b = n.x() * n.y() * a;
    let s = F8x3([one + sign * n.x() * n.x() * a, sign * b, -sign * n.x()]);
    let t = F8x3([b, sign + n.y() * n.y() * a, -n.y()]);
    // `Frame::to_local`.
    let wo = F8x3([(-dir).dot(s), (-dir).dot(t), (-dir).dot(n)]);
    let albedo_pi = F8x3::load(avx, &g.albedo).scale(avx.splat(FRAC_1_PI));

    // `sample_direct`: the BSDF towards the light sample and its density.
    let light_wi = F8x3::load(avx, &g.light_wi);
    let wi = F8x3([light_wi.dot(s), light_wi.dot(t), light_wi.dot(n)]);
    let lobe = wo.z().gt(zero) & wi.z().gt(zero);
    let f = F8x3::select(lobe, albedo_pi, F8x3([zero; 3]));
    let mut shadow = lit & !f.max_element().le(zero);
    let origin = spawn(avx, p, n, light_wi);
    let dist = avx.load(&g.light_dist);
    let light_n = F8x3::load(avx, &g.light_n);
    let target = p + light_wi.scale(dist);
    let pulled = spawn(avx, target, light_n, -light_wi);
    let target = F8x3::select(light_n.is_zero(zero), target, pulled);
    let d = target - origin;
    let len = d.dot(d).sqrt();
    let finite_dist = dist.is_finite();
    // A zero or NaN length: no shadow ray (and no estimate).
    shadow = shadow & (!finite_dist | len.gt(zero));
    let shadow_dir = F8x3::select(finite_dist, d.div(len), light_wi);
    let inf = avx.splat(f32::INFINITY);
    let shadow_tmax = finite_dist.select(len * avx.splat(1.0 - 1e-4), inf);
    let light_pdf = avx.load(&g.light_pmf) * avx.load(&g.light_pdf);
    // The power heuristic against the BSDF's density (`power_heuristic`).
    let bsdf_pdf_at_light = lobe.select(wi.z() * avx.splat(FRAC_1_PI), zero);
    let (pa, pb) = (light_pdf * light_pdf, bsdf_pdf_at_light * bsdf_pdf_at_light);
    let heuristic = pa
        .eq(zero)
        .select(zero, (!pa.is_finite()).select(one, pa / (pa + pb)));
    let no_mis = delta
        | avx.mask(if params.strategy == Strategy::Mis {
            0
        } else {
            !0
        });
    let weight = no_mis.select(one, heuristic);
    let k = wi.z().abs() * weight / light_pdf;
    let li = F8x3::load(avx, &g.light_li);
    let contribution = beta * (f * li).scale(k);

    // `Diffuse::sample` with `Material::sample_with`'s guard.
    let c = F8x3::load(avx, cosine);
    let bsdf_pdf = c.z() * avx.splat(FRAC_1_PI);
    let sampled = !wo.z().le(zero)
        & bsdf_pdf.gt(zero)
        & bsdf_pdf.is_finite()
        & albedo_pi.is_finite()
        & c.is_finite()
        & !c.z().eq(zero);
    // β ·= f·|cos θi|/pdf (`BsdfSample::weight`).
    let beta = beta * albedo_pi.scale(c.z().abs() / bsdf_pdf);
    let beta_ok = beta.is_finite() & !beta.max_element().le(zero);
    // Russian roulette; a diffuse bounce leaves η_scale as it is (η = 1).
    let q = (beta.max_element() * avx.load(&g.eta_scale)).min(avx.splat(0.95));
    let survives = !rr | !avx.load(&g.roulette).ge(q);
    let beta = F8x3::select(rr, beta.div(q), beta);
    // The next ray: `Frame::to_world`, `spawn_origin`, `normalize`.
    let wi = s.scale(c.x()) + t.scale(c.y()) + n.scale(c.z());
    let org = spawn(avx, p, n, wi);
    let recip = one / wi.dot(wi).sqrt();
    Scattered {
        shadow: shadow & fast,
        shadow_org: origin,
        shadow_dir,
        shadow_tmax,
        contribution,
        more: sampled & beta_ok & survives & fast,
        org,
        dir: wi.scale(recip),
        beta,
        bsdf_pdf,
    }
}
