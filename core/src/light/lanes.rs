//! Light samples from eight points at once, one per AVX lane, for the
//! integrator's lane step: point lights and rectangles sampled by area, in
//! [`Light::sample`]'s IEEE operations and order, so every lane gets the
//! bits of the point sampled alone (and the branches on the light's kind
//! and on the sample's validity, coin tosses to the branch predictor, are
//! gone). A rectangle whose solid-angle sampling pays at a lane's point
//! ([`spherical_pays`](super::spherical_pays)) is sampled by
//! [`SphericalRect`] in lanes, the code [`Light::sample`] runs for one
//! point.

use glam::Vec2;

use super::{Light, MIN_SOLID_ANGLE, SPHERICAL_MIN_SOLID_ANGLE, SphericalRect};
use crate::packet::{Avx2, F8, F8x3, LANES, Lanes3, M8};
use crate::settings::RectLightSampling;

/// The lights eight lanes sample, gathered lane by lane ([`gather`](Self::gather)).
#[derive(Default)]
pub(crate) struct LaneLights {
    /// Lanes sampling a point light, and a rectangle.
    point: u32,
    rect: u32,
    /// A point light's position, a rectangle's corner.
    at: Lanes3,
    /// A point light's intensity, a rectangle's radiance.
    emits: Lanes3,
    /// A rectangle's edges, unit normal and area.
    ex: Lanes3,
    ey: Lanes3,
    normal: Lanes3,
    area: [f32; LANES],
    /// The sample's two numbers.
    u: [[f32; LANES]; 2],
}

/// [`LaneLights::sample`]'s samples, as [`Light::sample`]'s `LightSample`s.
pub(crate) struct LaneSamples {
    /// Lanes where [`Light::sample`] returns a sample.
    pub valid: M8,
    pub wi: F8x3,
    pub dist: F8,
    pub li: F8x3,
    pub pdf: F8,
    pub delta: M8,
    pub n: F8x3,
}

#[inline(always)]
fn put3(v: &mut Lanes3, l: usize, x: glam::Vec3) {
    (v[0][l], v[1][l], v[2][l]) = (x.x, x.y, x.z);
}

impl LaneLights {
    /// Lane `l` samples `light` with `u`. False where the lanes do not
    /// sample lights of its kind: the caller samples it alone.
    #[inline(always)]
    pub(crate) fn gather(&mut self, l: usize, light: &Light, u: Vec2) -> bool {
        match *light {
            Light::Point {
                position,
                intensity,
            } => {
                self.point |= 1 << l;
                put3(&mut self.at, l, position);
                put3(&mut self.emits, l, intensity);
            }
            Light::Rect {
                corner,
                ex,
                ey,
                normal,
                area,
                radiance,
            } => {
                self.rect |= 1 << l;
                put3(&mut self.at, l, corner);
                put3(&mut self.emits, l, radiance);
                put3(&mut self.ex, l, ex);
                put3(&mut self.ey, l, ey);
                put3(&mut self.normal, l, normal);
                self.area[l] = area;
            }
            _ => return false,
        }
        (self.u[0][l], self.u[1][l]) = (u.x, u.y);
        true
    }

    /// [`Light::sample`] from each lane's point `p` of the light gathered
    /// for it; lanes without one get no sample.
    #[inline(always)]
    pub(crate) fn sample(&self, avx: Avx2, p: F8x3, rect: RectLightSampling) -> LaneSamples {
        let (zero, one) = (avx.splat(0.0), avx.splat(1.0));
        let (point, is_rect) = (avx.mask(self.point), avx.mask(self.rect));
        let at = F8x3::load(avx, &self.at);
        let emits = F8x3::load(avx, &self.emits);

        // A point light.
        let d = at - p;
        let dist2 = d.dot(d);
        let point_dist = dist2.sqrt();
        let point_wi = d.div(point_dist);
        let point_li = emits.div(dist2);
        let point_valid = point & !dist2.eq(zero);

        // A rectangle: behind it, or whether solid-angle sampling pays
        // (`spherical_pays`), else a point by area (`towards_surface`).
        let (ex, ey) = (F8x3::load(avx, &self.ex), F8x3::load(avx, &self.ey));
        let normal = F8x3::load(avx, &self.normal);
        let area = avx.load(&self.area);
        let facing = !(p - at).dot(normal).le(zero);
        let v = at + (ex + ey).scale(avx.splat(0.5)) - p;
        let d2 = v.dot(v);
        let pays = (area * v.dot(normal).abs())
            .gt(avx.splat(SPHERICAL_MIN_SOLID_ANGLE) * d2 * d2.sqrt())
            & avx.mask(if rect == RectLightSampling::SolidAngle {
                !0
            } else {
                0
            });
        let (ux, uy) = (avx.load(&self.u[0]), avx.load(&self.u[1]));
        let mut target = at + ex.scale(ux) + ey.scale(uy);
        // Solid-angle sampling where it pays and the guard lets it.
        let mut spherical = is_rect & facing & pays;
        let mut spherical_pdf = zero;
        if spherical.bits() != 0 {
            let sph = SphericalRect::new(at.0, ex.0, ey.0, p.0);
            spherical = spherical & sph.s.gt(avx.splat(MIN_SOLID_ANGLE));
            target = F8x3::select(spherical, F8x3(sph.sample(ux, uy)), target);
            spherical_pdf = one / sph.s;
        }
        let d = target - p;
        let dist = d.dot(d).sqrt();
        let wi = d.div(dist);
        let cos_l = -wi.dot(normal);
        // `area_to_solid_angle(1 / area, dist, cos_l)`, or 1 / S.
        let area_pdf = cos_l
            .le(zero)
            .select(zero, one / area * dist * dist / cos_l);
        let pdf = spherical.select(spherical_pdf, area_pdf);
        let rect_valid = is_rect & facing & !dist.eq(zero) & cos_l.gt(zero) & pdf.gt(zero);

        LaneSamples {
            valid: point_valid | rect_valid,
            wi: F8x3::select(point, point_wi, wi),
            dist: point.select(point_dist, dist),
            li: F8x3::select(point, point_li, emits),
            pdf: point.select(one, pdf),
            delta: point,
            n: F8x3::select(point, F8x3([zero; 3]), normal),
        }
    }
}
