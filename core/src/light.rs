//! Light sources and next-event estimation: each light samples a direction
//! from a reference point and reports the solid-angle pdf of that sample,
//! so BSDF-sampled hits can be weighted by MIS against the same density.

use std::f32::consts::PI;

use std::sync::Arc;

use glam::{Vec2, Vec3};

use crate::envmap::EnvMap;

use crate::accum::LUMINANCE;
use crate::sampling::{Frame, uniform_cone, uniform_sphere, uniform_triangle};
use crate::settings::RectLightSampling;

#[cfg(target_arch = "x86_64")]
pub(crate) mod lanes;
mod spherical;

use spherical::SphericalRect;

#[derive(Clone, Debug)]
pub(crate) enum Light {
    /// Radiant intensity `intensity` from a point.
    Point { position: Vec3, intensity: Vec3 },
    /// Irradiance `irradiance` arriving along `direction` (unit, direction of travel).
    Distant { direction: Vec3, irradiance: Vec3 },
    /// A point light shining along `direction` (unit): radiant intensity
    /// `intensity` inside the cone of cosine `cos_inner`, falling to 0 at
    /// `cos_outer` ([`spot_falloff`]).
    Spot {
        position: Vec3,
        direction: Vec3,
        intensity: Vec3,
        cos_inner: f32,
        cos_outer: f32,
    },
    /// Uniform radiance from all directions.
    Environment { radiance: Vec3 },
    /// Radiance `scale ×` an image from all directions, sampled ∝ its luminance.
    EnvironmentMap { scale: Vec3, map: Arc<EnvMap> },
    /// One-sided rectangle `corner + s·ex + t·ey`, s,t ∈ [0,1], ex ⟂ ey, emitting along `normal`.
    Rect {
        corner: Vec3,
        ex: Vec3,
        ey: Vec3,
        normal: Vec3,
        /// |ex × ey|, kept: every light sample needs it. Build with [`Light::rect`].
        area: f32,
        radiance: Vec3,
    },
    /// One-sided triangle emitting along `normal`.
    Triangle {
        p: [Vec3; 3],
        normal: Vec3,
        radiance: Vec3,
    },
    /// Sphere emitting outward.
    Sphere {
        center: Vec3,
        radius: f32,
        radiance: Vec3,
    },
}

/// A direction towards a light.
#[derive(Clone, Copy, Debug)]
pub(crate) struct LightSample {
    pub wi: Vec3,
    /// Distance to the sampled point; infinite for lights at infinity.
    pub dist: f32,
    /// Incident radiance (for delta lights: the delta's weight, e.g. I/r²).
    pub li: Vec3,
    /// Solid-angle density; 1 for delta lights.
    pub pdf: f32,
    pub delta: bool,
    /// Surface normal at the sampled point (zero for points and lights at
    /// infinity): shadow rays stop short of the surface along it.
    pub n: Vec3,
}

/// glTF's spot falloff (KHR_lights_punctual): the square of a linear ramp
/// in cos θ from the outer cone (0) to the inner cone (1).
pub(crate) fn spot_falloff(cos_theta: f32, cos_inner: f32, cos_outer: f32) -> f32 {
    let t = ((cos_theta - cos_outer) / (cos_inner - cos_outer).max(1e-4)).clamp(0.0, 1.0);
    t * t
}

fn luminance(v: Vec3) -> f32 {
    v.x * LUMINANCE[0] + v.y * LUMINANCE[1] + v.z * LUMINANCE[2]
}

/// Converts an area density at a point at distance `dist` seen under
/// `cos_light` into a solid-angle density: pdf_ω = pdf_A · r² / |cos θ'|.
#[inline]
fn area_to_solid_angle(pdf_area: f32, dist: f32, cos_light: f32) -> f32 {
    if cos_light <= 0.0 {
        return 0.0;
    }
    pdf_area * dist * dist / cos_light
}

/// Whether sampling the rectangle in solid angle is worth its cost from `p`:
/// only where the rectangle subtends more than [`SPHERICAL_MIN_SOLID_ANGLE`]
/// (estimated as A·cos θ'/d² from its centre). Further away, area sampling's
/// density varies little over the rectangle, so its variance is nearly the
/// same, for less work (cornell-box: RMSE +0.9…2.3 % per sample with area
/// sampling everywhere; with the f32 lanes of [`SphericalRect`] area
/// sampling everywhere renders ~7 % faster, with the earlier scalar f64
/// form 15–20 %). Sampling and [`Light::pdf`] decide alike from `p`, so MIS
/// stays exact.
#[inline]
fn spherical_pays(corner: Vec3, ex: Vec3, ey: Vec3, normal: Vec3, area: f32, p: Vec3) -> bool {
    let v = corner + 0.5 * (ex + ey) - p;
    let d2 = v.length_squared();
    // A·cos θ'/d² = A·|n·v|/d³.
    area * v.dot(normal).abs() > SPHERICAL_MIN_SOLID_ANGLE * d2 * d2.sqrt()
}

/// See [`spherical_pays`].
const SPHERICAL_MIN_SOLID_ANGLE: f32 = 0.1;

/// Below this solid angle the spherical-rectangle map loses precision and
/// area sampling is used instead (the pdf follows the same rule). Only a
/// guard (and NaN's exit): [`spherical_pays`] asks for 10⁴ times more.
const MIN_SOLID_ANGLE: f32 = 1e-5;

/// The spherical rectangle from `p` where a rectangle light is sampled in
/// solid angle: where `rect` asks for it, it [pays](spherical_pays) and
/// [`MIN_SOLID_ANGLE`] lets it; else `None`, and the light is sampled by
/// area. [`Light::sample`] and [`Light::pdf`] both ask here, so they
/// decide alike and MIS stays exact.
#[inline(always)]
fn solid_angle_sampling(
    rect: RectLightSampling,
    corner: Vec3,
    ex: Vec3,
    ey: Vec3,
    normal: Vec3,
    area: f32,
    p: Vec3,
) -> Option<SphericalRect<f32>> {
    if rect != RectLightSampling::SolidAngle || !spherical_pays(corner, ex, ey, normal, area, p) {
        return None;
    }
    let s = SphericalRect::new(
        corner.to_array(),
        ex.to_array(),
        ey.to_array(),
        p.to_array(),
    );
    (s.s > MIN_SOLID_ANGLE).then_some(s)
}

impl Light {
    /// The one-sided rectangle `corner + s·ex + t·ey`, s, t ∈ [0, 1]
    /// (ex ⟂ ey), emitting `radiance` along ex × ey.
    pub(crate) fn rect(corner: Vec3, ex: Vec3, ey: Vec3, radiance: Vec3) -> Light {
        let n = ex.cross(ey);
        Light::Rect {
            corner,
            ex,
            ey,
            normal: n.normalize(),
            area: n.length(),
            radiance,
        }
    }

    pub(crate) fn is_delta(&self) -> bool {
        matches!(
            self,
            Light::Point { .. } | Light::Distant { .. } | Light::Spot { .. }
        )
    }

    /// Radiance emitted towards a point that sees the emitting side along
    /// `dir` (from the point towards the light; only environment maps
    /// depend on it).
    #[inline]
    pub(crate) fn radiance(&self, dir: Vec3) -> Vec3 {
        match *self {
            Light::Environment { radiance }
            | Light::Rect { radiance, .. }
            | Light::Triangle { radiance, .. }
            | Light::Sphere { radiance, .. } => radiance,
            Light::EnvironmentMap { scale, ref map } => scale * map.radiance(dir),
            Light::Point { .. } | Light::Distant { .. } | Light::Spot { .. } => Vec3::ZERO,
        }
    }

    /// Emitted power (luminance), for light selection ∝ power. `scene_radius`
    /// bounds the scene for lights at infinity (pbrt-v4 §12.5).
    pub(crate) fn power(&self, scene_radius: f32) -> f32 {
        let r2 = scene_radius * scene_radius;
        match *self {
            Light::Point { intensity, .. } => 4.0 * PI * luminance(intensity),
            // pbrt-v4's estimate: the cone's solid angle with the ramp halved.
            Light::Spot {
                intensity,
                cos_inner,
                cos_outer,
                ..
            } => 2.0 * PI * (1.0 - 0.5 * (cos_inner + cos_outer)) * luminance(intensity),
            Light::Distant { irradiance, .. } => PI * r2 * luminance(irradiance),
            Light::Environment { radiance } => 4.0 * PI * PI * r2 * luminance(radiance),
            Light::EnvironmentMap { scale, ref map } => {
                4.0 * PI * PI * r2 * luminance(scale) * map.mean_luminance()
            }
            Light::Rect { area, radiance, .. } => PI * area * luminance(radiance),
            Light::Triangle { p, radiance, .. } => {
                PI * 0.5 * (p[1] - p[0]).cross(p[2] - p[0]).length() * luminance(radiance)
            }
            Light::Sphere {
                radius, radiance, ..
            } => PI * 4.0 * PI * radius * radius * luminance(radiance),
        }
    }

    /// Samples a direction from `p` towards the light. Inlined so that it
    /// compiles into the render loop's x86-64-v2 copy (`render::Row`).
    #[inline(always)]
    pub(crate) fn sample(&self, p: Vec3, u: Vec2, rect: RectLightSampling) -> Option<LightSample> {
        match *self {
            Light::Point {
                position,
                intensity,
            } => {
                let d = position - p;
                let dist2 = d.length_squared();
                if dist2 == 0.0 {
                    return None;
                }
                let dist = dist2.sqrt();
                Some(LightSample {
                    wi: d / dist,
                    dist,
                    li: intensity / dist2,
                    pdf: 1.0,
                    delta: true,
                    n: Vec3::ZERO,
                })
            }
            Light::Spot {
                position,
                direction,
                intensity,
                cos_inner,
                cos_outer,
            } => {
                let d = position - p;
                let dist2 = d.length_squared();
                if dist2 == 0.0 {
                    return None;
                }
                let dist = dist2.sqrt();
                let wi = d / dist;
                let falloff = spot_falloff(-wi.dot(direction), cos_inner, cos_outer);
                (falloff > 0.0).then_some(LightSample {
                    wi,
                    dist,
                    li: intensity * (falloff / dist2),
                    pdf: 1.0,
                    delta: true,
                    n: Vec3::ZERO,
                })
            }
            Light::Distant {
                direction,
                irradiance,
            } => Some(LightSample {
                wi: -direction,
                dist: f32::INFINITY,
                li: irradiance,
                pdf: 1.0,
                delta: true,
                n: Vec3::ZERO,
            }),
            Light::Environment { radiance } => Some(LightSample {
                wi: uniform_sphere(u),
                dist: f32::INFINITY,
                li: radiance,
                pdf: 1.0 / (4.0 * PI),
                delta: false,
                n: Vec3::ZERO,
            }),
            Light::EnvironmentMap { scale, ref map } => {
                let (wi, pdf) = map.sample(u)?;
                Some(LightSample {
                    wi,
                    dist: f32::INFINITY,
                    li: scale * map.radiance(wi),
                    pdf,
                    delta: false,
                    n: Vec3::ZERO,
                })
            }
            Light::Rect {
                corner,
                ex,
                ey,
                normal,
                area,
                radiance,
            } => {
                if (p - corner).dot(normal) <= 0.0 {
                    return None; // behind a one-sided emitter
                }
                match solid_angle_sampling(rect, corner, ex, ey, normal, area, p) {
                    Some(s) => towards_surface(
                        p,
                        Vec3::from_array(s.sample(u.x, u.y)),
                        normal,
                        radiance,
                        |_, _| 1.0 / s.s,
                    ),
                    None => towards_surface(
                        p,
                        corner + u.x * ex + u.y * ey,
                        normal,
                        radiance,
                        |dist, cos_l| area_to_solid_angle(1.0 / area, dist, cos_l),
                    ),
                }
            }
            Light::Triangle {
                p: tri,
                normal,
                radiance,
            } => {
                let (b0, b1, b2) = uniform_triangle(u);
                let target = b0 * tri[0] + b1 * tri[1] + b2 * tri[2];
                let area = 0.5 * (tri[1] - tri[0]).cross(tri[2] - tri[0]).length();
                towards_surface(p, target, normal, radiance, |dist, cos_l| {
                    area_to_solid_angle(1.0 / area, dist, cos_l)
                })
            }
            Light::Sphere {
                center,
                radius,
                radiance,
            } => {
                // Uniform in the cone the sphere subtends (pbrt-v4 §6.2.4).
                let dc2 = (center - p).length_squared();
                let r2 = radius * radius;
                if dc2 <= r2 {
                    return None; // inside: only the non-emitting side is visible
                }
                let (cos_max, one_minus) = cone_of(r2, dc2);
                let frame = Frame::new((center - p) / dc2.sqrt());
                let local = uniform_cone(u, cos_max);
                let wi = frame.to_world(local);
                // Distance to the near intersection of the sampled direction.
                let b = (center - p).dot(wi);
                let disc = (r2 - (dc2 - b * b)).max(0.0);
                let dist = (b - disc.sqrt()).max(0.0);
                Some(LightSample {
                    wi,
                    dist,
                    li: radiance,
                    pdf: 1.0 / (2.0 * PI * one_minus),
                    delta: false,
                    n: (p + wi * dist - center).normalize_or_zero(),
                })
            }
        }
    }

    /// Solid-angle density with which [`sample`](Self::sample) from `p`
    /// produces the direction `wi` that hits the light at `hit` (distance
    /// `dist`, surface normal `n`).
    #[inline(always)]
    pub(crate) fn pdf(
        &self,
        p: Vec3,
        wi: Vec3,
        dist: f32,
        n: Vec3,
        rect: RectLightSampling,
    ) -> f32 {
        match *self {
            Light::Point { .. } | Light::Distant { .. } | Light::Spot { .. } => 0.0,
            Light::Environment { .. } => 1.0 / (4.0 * PI),
            Light::EnvironmentMap { ref map, .. } => map.pdf(wi),
            Light::Rect {
                corner,
                ex,
                ey,
                normal,
                area,
                ..
            } => {
                if (p - corner).dot(normal) <= 0.0 {
                    return 0.0;
                }
                if let Some(s) = solid_angle_sampling(rect, corner, ex, ey, normal, area, p) {
                    return 1.0 / s.s;
                }
                area_to_solid_angle(1.0 / area, dist, -wi.dot(normal))
            }
            Light::Triangle { p: tri, .. } => {
                let area = 0.5 * (tri[1] - tri[0]).cross(tri[2] - tri[0]).length();
                area_to_solid_angle(1.0 / area, dist, -wi.dot(n))
            }
            Light::Sphere { center, radius, .. } => {
                let dc2 = (center - p).length_squared();
                let r2 = radius * radius;
                if dc2 <= r2 {
                    return 0.0;
                }
                let (_, one_minus) = cone_of(r2, dc2);
                1.0 / (2.0 * PI * one_minus)
            }
        }
    }
}

/// The sample towards `target` on a one-sided emitter with normal `normal`;
/// `pdf(dist, cos θ')` gives its solid-angle density. `None` when the point
/// faces away or the density vanishes.
#[inline]
fn towards_surface(
    p: Vec3,
    target: Vec3,
    normal: Vec3,
    radiance: Vec3,
    pdf: impl FnOnce(f32, f32) -> f32,
) -> Option<LightSample> {
    let d = target - p;
    let dist = d.length();
    if dist == 0.0 {
        return None;
    }
    let wi = d / dist;
    let cos_l = -wi.dot(normal);
    let pdf = pdf(dist, cos_l);
    (cos_l > 0.0 && pdf > 0.0).then_some(LightSample {
        wi,
        dist,
        li: radiance,
        pdf,
        delta: false,
        n: normal,
    })
}

/// cos θmax of the cone a sphere subtends and 1 − cos θmax, the latter by
/// a Taylor expansion when the sphere is tiny (avoids cancellation).
fn cone_of(r2: f32, dc2: f32) -> (f32, f32) {
    let sin2 = r2 / dc2;
    let cos_max = (1.0 - sin2).max(0.0).sqrt();
    let one_minus = if sin2 < 0.00068523 {
        sin2 / 2.0
    } else {
        1.0 - cos_max
    };
    (cos_max, one_minus)
}

/// A discrete distribution over lights ∝ their power.
#[derive(Clone, Debug, Default)]
pub(crate) struct LightDistribution {
    /// Indices of the lights it can choose.
    lights: Vec<u32>,
    /// Inclusive cumulative probabilities, last = 1.
    cdf: Vec<f32>,
    /// pmf by light index (0 for lights it never chooses).
    pmf: Vec<f32>,
}

impl LightDistribution {
    pub(crate) fn new(
        lights: &[Light],
        scene_radius: f32,
        filter: impl Fn(&Light) -> bool,
    ) -> Self {
        let powers: Vec<f32> = lights
            .iter()
            .map(|l| {
                if filter(l) {
                    l.power(scene_radius).max(0.0)
                } else {
                    0.0
                }
            })
            .collect();
        let total: f64 = powers.iter().map(|&p| p as f64).sum();
        let mut dist = LightDistribution {
            pmf: vec![0.0; lights.len()],
            ..Default::default()
        };
        if total.is_nan() || total <= 0.0 || !total.is_finite() {
            return dist;
        }
        let mut acc = 0.0f64;
        for (i, &p) in powers.iter().enumerate() {
            if p > 0.0 {
                acc += p as f64;
                dist.lights.push(i as u32);
                dist.cdf.push((acc / total) as f32);
                dist.pmf[i] = (p as f64 / total) as f32;
            }
        }
        if let Some(last) = dist.cdf.last_mut() {
            *last = 1.0;
        }
        dist
    }

    /// A light index and its probability; `None` when there is nothing to sample.
    #[inline]
    #[cfg(any(test, feature = "kernels"))]
    pub(crate) fn sample(&self, u: f32) -> Option<(u32, f32)> {
        self.sample_with(|| u)
    }

    /// [`sample`](Self::sample) that draws `u` only when there is a choice
    /// to make (with one light, every u picks it).
    #[inline(always)]
    pub(crate) fn sample_with(&self, u: impl FnOnce() -> f32) -> Option<(u32, f32)> {
        match self.lights.len() {
            0 => return None,
            1 => return Some((self.lights[0], self.pmf[self.lights[0] as usize])),
            _ => {}
        }
        let u = u();
        let i = self
            .cdf
            .partition_point(|&c| c <= u)
            .min(self.lights.len() - 1);
        let light = self.lights[i];
        Some((light, self.pmf[light as usize]))
    }

    /// Whether [`sample_with`](Self::sample_with) draws its number: there
    /// are several lights to choose from.
    #[inline]
    #[cfg(target_arch = "x86_64")]
    pub(crate) fn is_choice(&self) -> bool {
        self.lights.len() > 1
    }

    #[inline]
    pub(crate) fn pmf(&self, light: u32) -> f32 {
        self.pmf.get(light as usize).copied().unwrap_or(0.0)
    }
}

#[cfg(test)]
// Tests may take the platform's maths library (clippy.toml).
#[allow(clippy::disallowed_methods)]
mod tests {
    use super::*;
    use crate::stats_test::{TestRng, chi2_directions};

    /// Where a direction from `p` hits a rectangle light (distance, normal).
    fn hit_rect(corner: Vec3, ex: Vec3, ey: Vec3, p: Vec3, w: Vec3) -> Option<(f32, Vec3)> {
        let n = ex.cross(ey).normalize();
        let denom = w.dot(n);
        if denom.abs() < 1e-8 {
            return None;
        }
        let t = (corner - p).dot(n) / denom;
        if t <= 0.0 {
            return None;
        }
        let q = p + w * t - corner;
        let (s, u) = (
            q.dot(ex) / ex.length_squared(),
            q.dot(ey) / ey.length_squared(),
        );
        ((0.0..=1.0).contains(&s) && (0.0..=1.0).contains(&u)).then_some((t, n))
    }

    #[test]
    fn rectangle_light_sampling_follows_its_pdf_in_both_modes() {
        let (corner, ex, ey) = (
            Vec3::new(-0.23, 0.99, -0.18),
            Vec3::new(0.46, 0.0, 0.0),
            Vec3::new(0.0, 0.0, 0.38),
        );
        let light = Light::rect(corner, ex, ey, Vec3::ONE);
        for mode in [RectLightSampling::Area, RectLightSampling::SolidAngle] {
            for p in [
                Vec3::new(0.0, 0.5, 0.0),
                Vec3::new(0.6, -0.9, 0.3),
                Vec3::new(0.1, 0.9, 0.05),
            ] {
                chi2_directions(
                    &format!("rect {mode:?} from {p}"),
                    300_000,
                    |rng: &mut TestRng| light.sample(p, rng.next2(), mode).map(|s| s.wi),
                    |w| match hit_rect(corner, ex, ey, p, w) {
                        Some((t, n)) => light.pdf(p, w, t, n, mode),
                        None => 0.0,
                    },
                );
            }
        }
    }

    #[test]
    fn sphere_light_sampling_follows_its_pdf() {
        let (center, radius) = (Vec3::new(0.2, 0.3, -0.1), 0.4);
        let light = Light::Sphere {
            center,
            radius,
            radiance: Vec3::ONE,
        };
        let p = Vec3::new(0.0, -0.8, 0.4);
        chi2_directions(
            "sphere",
            300_000,
            |rng: &mut TestRng| {
                light
                    .sample(p, rng.next2(), RectLightSampling::SolidAngle)
                    .map(|s| s.wi)
            },
            |w| {
                let f = p - center;
                let b = f.dot(w);
                let hit = b * b - (f.length_squared() - radius * radius) >= 0.0 && b < 0.0;
                if hit {
                    light.pdf(p, w, 1.0, Vec3::Z, RectLightSampling::SolidAngle)
                } else {
                    0.0
                }
            },
        );
    }

    #[test]
    fn light_choice_is_proportional_to_power() {
        let lights = [
            Light::Point {
                position: Vec3::ZERO,
                intensity: Vec3::ONE,
            },
            Light::Point {
                position: Vec3::ZERO,
                intensity: Vec3::splat(3.0),
            },
        ];
        let d = LightDistribution::new(&lights, 1.0, |_| true);
        assert!((d.pmf(0) - 0.25).abs() < 1e-6 && (d.pmf(1) - 0.75).abs() < 1e-6);
        assert_eq!(d.sample(0.1).unwrap().0, 0);
        assert_eq!(d.sample(0.3).unwrap().0, 1);
    }
}
