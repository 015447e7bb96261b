//! Environment maps: radiance from every direction, read from a
//! latitude–longitude image in the OpenEXR convention (the one USD's
//! DomeLight uses), and importance-sampled ∝ luminance (pbrt-v4 §12.5.3).
//!
//! Direction ↔ image: with latitude λ ∈ [−π/2, π/2] and longitude
//! φ ∈ [−π, π], d = (cos λ sin φ, sin λ, cos λ cos φ); the image's u runs
//! from φ = +π (left) to φ = −π (right), v from λ = −π/2 (bottom) to +π/2
//! (top). With θ = π/2 − λ the polar angle, u = ½ − φ/2π and v = 1 − θ/π.
//!
//! Sampling picks a texel from a piecewise-constant 2-D distribution, then a
//! uniform point inside it. In (u, v) the density is p(u, v) = P_texel·W·H;
//! since dω = sin θ dθ dφ = 2π² sin θ du dv, the solid-angle density is
//! p(u, v) / (2π² sin θ). Texel weights are the *largest* luminance in the
//! texel's 3×3 neighbourhood times sin θ at its centre: the bilinear
//! lookup blends neighbours, so a dark texel next to a bright one still
//! has radiance inside it, and must keep a non-zero pdf there for
//! light-only estimators to stay unbiased.

use std::f32::consts::PI;
use std::fmt;

use glam::{Mat3, Vec2, Vec3};

use crate::accum::LUMINANCE;
use crate::texture::Texture;

pub(crate) struct EnvMap {
    texture: Texture,
    /// Map space → world (a rotation) and back.
    to_world: Mat3,
    to_map: Mat3,
    /// Inclusive cumulative probabilities of the rows (top first).
    rows: Vec<f32>,
    /// Per row, inclusive cumulative probabilities of its texels.
    columns: Vec<f32>,
    /// Probability of each texel, row-major from the top.
    texel_pmf: Vec<f32>,
    /// Mean luminance over the sphere (solid-angle weighted), for light selection.
    mean_luminance: f32,
}

impl fmt::Debug for EnvMap {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "EnvMap({}×{}, mean luminance {})",
            self.texture.width(),
            self.texture.height(),
            self.mean_luminance
        )
    }
}

fn luminance(c: Vec3) -> f32 {
    c.dot(Vec3::from(LUMINANCE))
}

/// (u, v) of a unit map-space direction.
fn uv_of(d: Vec3) -> Vec2 {
    let phi = libm::atan2f(d.x, d.z);
    let theta = libm::acosf(d.y.clamp(-1.0, 1.0));
    Vec2::new(0.5 - phi / (2.0 * PI), 1.0 - theta / PI)
}

/// Unit map-space direction of (u, v), and sin θ there.
fn direction_of(uv: Vec2) -> (Vec3, f32) {
    let phi = PI * (1.0 - 2.0 * uv.x);
    let theta = PI * (1.0 - uv.y);
    let (sin_t, cos_t) = (libm::sinf(theta), libm::cosf(theta));
    let (sin_p, cos_p) = (libm::sinf(phi), libm::cosf(phi));
    (Vec3::new(sin_t * sin_p, cos_t, sin_t * cos_p), sin_t)
}

/// Index of the first cumulative value above `u`, and `u` rescaled to
/// [0, 1) within that entry.
fn pick(cdf: &[f32], u: f32) -> (usize, f32) {
    let i = cdf.partition_point(|&c| c <= u).min(cdf.len() - 1);
    let lo = if i == 0 { 0.0 } else { cdf[i - 1] };
    let width = cdf[i] - lo;
    let t = if width > 0.0 { (u - lo) / width } else { 0.5 };
    (i, t.clamp(0.0, 1.0 - f32::EPSILON))
}

impl EnvMap {
    /// `to_world` must be a rotation (checked by the scene description).
    pub(crate) fn new(texture: Texture, to_world: Mat3) -> EnvMap {
        let (w, h) = (texture.width() as usize, texture.height() as usize);
        let lum: Vec<f32> = (0..h)
            .flat_map(|y| (0..w).map(move |x| (x, y)))
            .map(|(x, y)| luminance(texture.texel(x as u32, y as u32)).max(0.0))
            .collect();
        let mut weights = vec![0f64; w * h];
        let mut mean = 0f64;
        let mut solid = 0f64;
        for y in 0..h {
            let sin_theta = libm::sin(std::f64::consts::PI * (y as f64 + 0.5) / h as f64);
            for x in 0..w {
                let mut m = 0f32;
                for dy in [-1i64, 0, 1] {
                    let yy = (y as i64 + dy).clamp(0, h as i64 - 1) as usize;
                    for dx in [-1i64, 0, 1] {
                        let xx = (x as i64 + dx).rem_euclid(w as i64) as usize;
                        m = m.max(lum[yy * w + xx]);
                    }
                }
                weights[y * w + x] = m as f64 * sin_theta;
                mean += lum[y * w + x] as f64 * sin_theta;
                solid += sin_theta;
            }
        }
        let total: f64 = weights.iter().sum();
        let mut rows = Vec::with_capacity(h);
        let mut columns = Vec::with_capacity(w * h);
        let mut texel_pmf = Vec::with_capacity(w * h);
        let mut acc = 0f64;
        for y in 0..h {
            let row = &weights[y * w..(y + 1) * w];
            let row_total: f64 = row.iter().sum();
            acc += row_total;
            rows.push(if total > 0.0 {
                (acc / total) as f32
            } else {
                0.0
            });
            let mut c = 0f64;
            for &wt in row {
                c += wt;
                columns.push(if row_total > 0.0 {
                    (c / row_total) as f32
                } else {
                    1.0
                });
                texel_pmf.push(if total > 0.0 {
                    (wt / total) as f32
                } else {
                    0.0
                });
            }
            if let Some(last) = columns.last_mut() {
                *last = 1.0;
            }
        }
        if let Some(last) = rows.last_mut()
            && total > 0.0
        {
            *last = 1.0;
        }
        EnvMap {
            texture,
            to_world,
            to_map: to_world.transpose(),
            rows,
            columns,
            texel_pmf,
            mean_luminance: if solid > 0.0 {
                (mean / solid) as f32
            } else {
                0.0
            },
        }
    }

    pub(crate) fn mean_luminance(&self) -> f32 {
        self.mean_luminance
    }

    /// Radiance arriving from world direction `dir` (unit, pointing away from the receiver).
    #[inline]
    pub(crate) fn radiance(&self, dir: Vec3) -> Vec3 {
        self.texture
            .lookup_clamped_v(uv_of((self.to_map * dir).normalize()))
    }

    /// A world direction ∝ the map's luminance, with its solid-angle pdf.
    pub(crate) fn sample(&self, u: Vec2) -> Option<(Vec3, f32)> {
        if self.rows.last().is_none_or(|&l| l <= 0.0) {
            return None;
        }
        let (w, h) = (
            self.texture.width() as usize,
            self.texture.height() as usize,
        );
        let (y, dv) = pick(&self.rows, u.y);
        let (x, du) = pick(&self.columns[y * w..(y + 1) * w], u.x);
        let pmf = self.texel_pmf[y * w + x];
        let uv = Vec2::new((x as f32 + du) / w as f32, 1.0 - (y as f32 + dv) / h as f32);
        let (d, sin_theta) = direction_of(uv);
        if pmf <= 0.0 || sin_theta <= 0.0 {
            return None;
        }
        let pdf = pmf * (w * h) as f32 / (2.0 * PI * PI * sin_theta);
        Some(((self.to_world * d).normalize(), pdf))
    }

    /// The solid-angle density with which [`sample`](Self::sample) yields world direction `dir`.
    pub(crate) fn pdf(&self, dir: Vec3) -> f32 {
        let d = (self.to_map * dir).normalize();
        // Not √(1 − y²): that loses all precision near the poles.
        let sin_theta = Vec2::new(d.x, d.z).length();
        if sin_theta <= 0.0 {
            return 0.0;
        }
        let (w, h) = (
            self.texture.width() as usize,
            self.texture.height() as usize,
        );
        let uv = uv_of(d);
        let x = ((uv.x * w as f32) as usize).min(w - 1);
        let y = (((1.0 - uv.y) * h as f32) as usize).min(h - 1);
        self.texel_pmf[y * w + x] * (w * h) as f32 / (2.0 * PI * PI * sin_theta)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::stats_test::{TestRng, chi2_directions};

    /// 8×4 map: dark everywhere but one bright texel and a dim band.
    fn map() -> EnvMap {
        let (w, h) = (8u32, 4u32);
        let mut data = vec![0.05f32; (w * h * 3) as usize];
        for x in 0..w as usize {
            for c in 0..3 {
                data[(2 * w as usize + x) * 3 + c] = 0.3; // a band below the horizon
            }
        }
        for c in 0..3 {
            data[(w as usize + 5) * 3 + c] = 20.0; // a bright texel above it
        }
        // A test's rotation may take the platform's trigonometry.
        #[allow(clippy::disallowed_methods)]
        let rotation = Mat3::from_rotation_y(0.7);
        EnvMap::new(Texture::linear(w, h, data), rotation)
    }

    #[test]
    fn directions_and_image_coordinates_follow_the_openexr_latlong_convention() {
        let close = |a: Vec3, b: Vec3| (a - b).length() < 1e-5;
        assert!(
            close(direction_of(Vec2::new(0.5, 0.5)).0, Vec3::Z),
            "centre looks along +z"
        );
        assert!(
            close(direction_of(Vec2::new(0.25, 0.5)).0, Vec3::X),
            "a quarter in: +x"
        );
        assert!(
            close(direction_of(Vec2::new(0.0, 0.5)).0, Vec3::NEG_Z),
            "left edge: −z"
        );
        assert!(
            close(direction_of(Vec2::new(0.3, 1.0)).0, Vec3::Y),
            "top row: +y"
        );
        for uv in [
            Vec2::new(0.1, 0.2),
            Vec2::new(0.8, 0.9),
            Vec2::new(0.5, 0.5),
        ] {
            let back = uv_of(direction_of(uv).0);
            assert!((back - uv).length() < 1e-5, "{uv} → {back}");
        }
    }

    #[test]
    fn sampled_directions_follow_the_reported_pdf() {
        let m = map();
        chi2_directions(
            "environment map",
            300_000,
            |rng: &mut TestRng| m.sample(rng.next2()).map(|(d, _)| d),
            |d| m.pdf(d),
        );
        // The pdf a sample reports is the one `pdf` gives for its direction.
        let mut rng = TestRng::new(11);
        for _ in 0..1000 {
            if let Some((d, p)) = m.sample(rng.next2()) {
                assert!((p - m.pdf(d)).abs() <= 1e-3 * p, "{d}: {p} vs {}", m.pdf(d));
            }
        }
    }

    #[test]
    fn the_pdf_integrates_to_one_and_covers_every_lit_direction() {
        let m = map();
        let mut rng = TestRng::new(3);
        let n = 200_000;
        let mut integral = 0.0f64;
        for _ in 0..n {
            let d = crate::sampling::uniform_sphere(rng.next2());
            let p = m.pdf(d);
            assert!(
                m.radiance(d).max_element() <= 0.0 || p > 0.0,
                "{d}: lit but pdf 0"
            );
            integral += p as f64 * 4.0 * std::f64::consts::PI / n as f64;
        }
        assert!((integral - 1.0).abs() < 0.02, "∫ pdf dω = {integral}");
    }
}
