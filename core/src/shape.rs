//! Primitives the rays hit: triangles (watertight test), parallelograms
//! (the scene format's quads and cube faces, one test instead of two
//! triangles') and analytic spheres.

use glam::{Mat3A, Vec2, Vec3, Vec3A};

/// No light on this primitive.
pub(crate) const NO_LIGHT: u32 = u32::MAX;

/// No shading attributes on this primitive: it shades with its geometric
/// normal and texture coordinates (0, 0) (spheres compute theirs).
pub(crate) const NO_ATTRIBUTES: u32 = u32::MAX;

/// What a triangle carries besides its geometry, read only at its hits —
/// kept out of [`Primitive`] so traversal touches no more memory for it.
#[derive(Clone, Copy, Debug)]
pub(crate) struct TriangleAttributes {
    /// Unit shading normals at p0, p1, p2, on the side of the geometric normal.
    pub normals: Option<[Vec3; 3]>,
    pub uvs: Option<[Vec2; 3]>,
}

#[derive(Clone, Copy, Debug)]
pub(crate) struct Triangle {
    pub p: [Vec3; 3],
    /// Unit geometric normal, (p1−p0)×(p2−p0) normalised: the side that reflects and emits.
    pub n: Vec3,
}

/// A planar parallelogram `corner + u·e1 + v·e2`, u, v ∈ [0, 1]: a quad or
/// a cube face as one primitive. Half the primitives of its two triangles,
/// and its test (a plane hit and two dot products) costs less than one
/// watertight triangle test: on the Cornell box a closest-hit ray made 3.3
/// triangle tests on average.
///
/// Stored as the corner, the unit normal and the dual basis (a1, a2) of
/// (e1, e2) in the plane, a1·e1 = a2·e2 = 1, a1·e2 = a2·e1 = 0, so that a
/// point's (u, v) are two dot products. Same size as a [`Triangle`].
#[derive(Clone, Copy, Debug)]
pub(crate) struct Parallelogram {
    pub corner: Vec3,
    /// Unit normal (e1 × e2 normalised): the side that reflects and emits.
    pub n: Vec3,
    a1: Vec3,
    a2: Vec3,
}

/// How far outside [0, 1] a parallelogram's (u, v) may fall and still hit.
/// Neighbouring faces (a box's edges, a room's corners) then overlap by
/// 10⁻⁵ of an edge instead of leaving a crack where both tests round
/// outwards: unlike the watertight triangle test, the plane test is not
/// exact along shared edges. Rounding errors of u and v are ~10⁻⁷.
pub(crate) const EDGE_SLACK: f32 = 1e-5;

impl Parallelogram {
    /// The parallelogram spanned by `e1` and `e2` from `corner`; `None`
    /// when degenerate. Set up in f64, rounded once.
    pub(crate) fn new(corner: Vec3, e1: Vec3, e2: Vec3) -> Option<Parallelogram> {
        let (e1d, e2d) = (e1.as_dvec3(), e2.as_dvec3());
        let n = e1d.cross(e2d);
        let n2 = n.length_squared();
        if !(n2 > 0.0 && n2.is_finite()) {
            return None;
        }
        let a1 = e2d.cross(n) / n2;
        let a2 = n.cross(e1d) / n2;
        let unit = (n / n2.sqrt()).as_vec3();
        (unit.length_squared() > 0.0).then(|| Parallelogram {
            corner,
            n: unit,
            a1: a1.as_vec3(),
            a2: a2.as_vec3(),
        })
    }

    /// Corner, unit normal and dual basis (a1, a2): what the test reads.
    #[cfg(target_arch = "x86_64")]
    pub(crate) fn parts(&self) -> (Vec3, Vec3, Vec3, Vec3) {
        (self.corner, self.n, self.a1, self.a2)
    }

    /// The edges (e1, e2), recovered from the dual basis: e1 ⟂ a2, n with
    /// a1·e1 = 1, and likewise e2. For bounds only.
    fn edges(&self) -> (Vec3, Vec3) {
        let (n, a1, a2) = (self.n.as_dvec3(), self.a1.as_dvec3(), self.a2.as_dvec3());
        let e1 = a2.cross(n);
        let e2 = n.cross(a1);
        ((e1 / e1.dot(a1)).as_vec3(), (e2 / e2.dot(a2)).as_vec3())
    }
}

#[derive(Clone, Copy, Debug)]
pub(crate) struct Sphere {
    pub center: Vec3,
    pub radius: f32,
}

#[derive(Clone, Copy, Debug)]
pub(crate) enum Shape {
    Triangle(Triangle),
    Parallelogram(Parallelogram),
    Sphere(Sphere),
}

/// A shape with what it is made of.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Primitive {
    pub shape: Shape,
    pub material: u32,
    /// Index into the scene's lights when emissive, else [`NO_LIGHT`].
    pub light: u32,
    /// Index into the scene's attributes, else [`NO_ATTRIBUTES`]; set for
    /// every primitive that needs shading work (attributes or a textured material).
    pub attributes: u32,
}

impl Primitive {
    pub(crate) fn aabb(&self) -> obvhs::aabb::Aabb {
        match self.shape {
            Shape::Triangle(t) => {
                let min = t.p[0].min(t.p[1]).min(t.p[2]);
                let max = t.p[0].max(t.p[1]).max(t.p[2]);
                obvhs::aabb::Aabb::new(min.into(), max.into())
            }
            Shape::Parallelogram(q) => {
                let (e1, e2) = q.edges();
                let c = [q.corner, q.corner + e1, q.corner + e2, q.corner + e1 + e2];
                let min = c[0].min(c[1]).min(c[2]).min(c[3]);
                let max = c[0].max(c[1]).max(c[2]).max(c[3]);
                // Room for the edge slack and the edges' recovery rounding.
                let pad = Vec3::splat(1e-4 * (max - min).max_element());
                obvhs::aabb::Aabb::new((min - pad).into(), (max + pad).into())
            }
            Shape::Sphere(s) => {
                let r = Vec3::splat(s.radius);
                obvhs::aabb::Aabb::new((s.center - r).into(), (s.center + r).into())
            }
        }
    }
}

/// Per-ray constants of the watertight ray/triangle test (Woop, Benthin &
/// Wald 2013, "Watertight Ray/Triangle Intersection", JCGT 2(1)): the ray is
/// sheared so that it points down +z, then the triangle's 2-D edge functions
/// decide the hit. Edges shared by two triangles are evaluated identically
/// from both sides, so no ray slips through a seam.
///
/// The paper's axis permutation and shear are folded into one matrix whose
/// rows each hold one or two non-zero entries (1 and −S), so a vertex is
/// transformed with three SIMD multiply-adds instead of nine data-dependent
/// component lookups. The zero entries add exact zeros, so every value is
/// rounded exactly as in the paper's scalar form.
#[derive(Clone, Copy, Debug)]
pub(crate) struct RayShear {
    org: Vec3A,
    /// Rows: (x − Sx·z), (y − Sy·z), Sz·z in the permuted frame.
    shear: Mat3A,
}

impl RayShear {
    #[inline]
    pub(crate) fn new(org: Vec3, dir: Vec3) -> RayShear {
        let a = dir.abs();
        let kz = if a.x > a.y {
            if a.x > a.z { 0 } else { 2 }
        } else if a.y > a.z {
            1
        } else {
            2
        };
        let mut kx = (kz + 1) % 3;
        let mut ky = (kx + 1) % 3;
        if dir[kz] < 0.0 {
            std::mem::swap(&mut kx, &mut ky);
        }
        let (sx, sy, sz) = (dir[kx] / dir[kz], dir[ky] / dir[kz], 1.0 / dir[kz]);
        let e = |k: usize| Vec3A::AXES[k];
        let rows = Mat3A::from_cols(e(kx) - sx * e(kz), e(ky) - sy * e(kz), sz * e(kz));
        RayShear {
            org: org.into(),
            shear: rows.transpose(),
        }
    }
}

/// Distance along the ray to the hit and barycentrics (b1, b2) of p1 and p2;
/// `None` for a miss or a hit outside (tmin, tmax).
#[inline]
pub(crate) fn intersect_triangle(
    t: &Triangle,
    ray: &RayShear,
    tmin: f32,
    tmax: f32,
) -> Option<(f32, f32, f32)> {
    let a = ray.shear * (Vec3A::from(t.p[0]) - ray.org);
    let b = ray.shear * (Vec3A::from(t.p[1]) - ray.org);
    let c = ray.shear * (Vec3A::from(t.p[2]) - ray.org);
    let (ax, ay, az) = (a.x, a.y, a.z);
    let (bx, by, bz) = (b.x, b.y, b.z);
    let (cx, cy, cz) = (c.x, c.y, c.z);
    let mut u = cx * by - cy * bx;
    let mut v = ax * cy - ay * cx;
    let mut w = bx * ay - by * ax;
    if u == 0.0 || v == 0.0 || w == 0.0 {
        // On an edge in single precision: decide in double, as the paper prescribes.
        u = (cx as f64 * by as f64 - cy as f64 * bx as f64) as f32;
        v = (ax as f64 * cy as f64 - ay as f64 * cx as f64) as f32;
        w = (bx as f64 * ay as f64 - by as f64 * ax as f64) as f32;
    }
    if (u < 0.0 || v < 0.0 || w < 0.0) && (u > 0.0 || v > 0.0 || w > 0.0) {
        return None;
    }
    let det = u + v + w;
    if det == 0.0 {
        return None;
    }
    let tt = (u * az + v * bz + w * cz) / det;
    if !(tt > tmin && tt < tmax) {
        return None;
    }
    Some((tt, v / det, w / det))
}

/// Distance along the ray to the plane hit and its (u, v) when they lie
/// in the parallelogram (within [`EDGE_SLACK`]); `None` for a miss, a ray
/// parallel to the plane, or a hit outside (tmin, tmax).
#[inline]
pub(crate) fn intersect_parallelogram(
    q: &Parallelogram,
    org: Vec3,
    dir: Vec3,
    tmin: f32,
    tmax: f32,
) -> Option<(f32, f32, f32)> {
    let rel = q.corner - org;
    // A ray in the plane gives 0/0 or x/0: NaN or ±∞, rejected below.
    let t = q.n.dot(rel) / q.n.dot(dir);
    if !(t > tmin && t < tmax) {
        return None;
    }
    let h = dir * t - rel;
    let (u, v) = (q.a1.dot(h), q.a2.dot(h));
    let inside = |x: f32| (-EDGE_SLACK..=1.0 + EDGE_SLACK).contains(&x);
    (inside(u) && inside(v)).then_some((t, u, v))
}

/// Nearest sphere hit in (tmin, tmax), with the numerically careful
/// discriminant of Haines et al., "Precision Improvements for Ray/Sphere
/// Intersection" (Ray Tracing Gems, ch. 7). `dir` must be unit length.
#[inline]
pub(crate) fn intersect_sphere(
    s: &Sphere,
    org: Vec3,
    dir: Vec3,
    tmin: f32,
    tmax: f32,
) -> Option<f32> {
    let f = org - s.center;
    let b = -f.dot(dir);
    let l = f + b * dir;
    let r2 = s.radius * s.radius;
    let disc = r2 - l.length_squared();
    if disc < 0.0 {
        return None;
    }
    let c = f.length_squared() - r2;
    let q = b + b.signum() * disc.sqrt();
    if q == 0.0 {
        return None;
    }
    let (t0, t1) = {
        let a = c / q;
        if a < q { (a, q) } else { (q, a) }
    };
    if t0 > tmin && t0 < tmax {
        Some(t0)
    } else if t1 > tmin && t1 < tmax {
        Some(t1)
    } else {
        None
    }
}

pub(crate) fn to_a(v: Vec3) -> Vec3A {
    v.into()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_parallelogram_is_hit_where_its_two_triangles_are() {
        let (corner, e1, e2) = (
            Vec3::new(-0.3, 0.2, 0.1),
            Vec3::new(1.1, 0.2, -0.3),
            Vec3::new(0.1, 0.9, 0.4),
        );
        let q = Parallelogram::new(corner, e1, e2).unwrap();
        let c = [corner, corner + e1, corner + e1 + e2, corner + e2];
        let tri = |a: Vec3, b: Vec3, c: Vec3| Triangle {
            p: [a, b, c],
            n: (b - a).cross(c - a).normalize(),
        };
        let halves = [tri(c[0], c[1], c[2]), tri(c[0], c[2], c[3])];
        assert!((q.n - halves[0].n).length() < 1e-6);
        let mut state = 0x9e37_79b9u32;
        let mut uniform = move || {
            state = state.wrapping_mul(747_796_405).wrapping_add(2_891_336_453);
            (state >> 8) as f32 / (1u32 << 24) as f32
        };
        let (mut hits, mut near_edges) = (0, 0);
        for _ in 0..20_000 {
            let org = Vec3::new(uniform(), uniform(), uniform()) * 4.0 - 2.0 + q.n * 3.0;
            // Aim at a point of the plane around the parallelogram.
            let (u, v) = (1.4 * uniform() - 0.2, 1.4 * uniform() - 0.2);
            let dir = (corner + u * e1 + v * e2 - org).normalize();
            let shear = RayShear::new(org, dir);
            let by_triangles = halves
                .iter()
                .find_map(|t| intersect_triangle(t, &shear, 0.0, f32::INFINITY));
            let by_plane = intersect_parallelogram(&q, org, dir, 0.0, f32::INFINITY);
            let edge_distance = [u, v, 1.0 - u, 1.0 - v].map(f32::abs);
            if edge_distance.iter().any(|&d| d < 1e-4) {
                near_edges += 1;
                continue; // within rounding (and the slack) of an edge
            }
            match (by_triangles, by_plane) {
                (None, None) => {}
                (Some((t0, ..)), Some((t1, pu, pv))) => {
                    hits += 1;
                    assert!((t0 - t1).abs() <= 1e-5 * t0, "t {t0} vs {t1}");
                    assert!(
                        (pu - u).abs() < 1e-4 && (pv - v).abs() < 1e-4,
                        "({pu}, {pv}) vs ({u}, {v})"
                    );
                }
                other => panic!("(u, v) = ({u}, {v}): triangles and plane disagree: {other:?}"),
            }
        }
        assert!(hits > 8_000, "{hits} hits, {near_edges} skipped");
    }

    #[test]
    fn rays_parallel_to_a_parallelogram_or_behind_their_origin_miss() {
        let q = Parallelogram::new(Vec3::ZERO, Vec3::X, Vec3::Y).unwrap();
        let along =
            intersect_parallelogram(&q, Vec3::new(-1.0, 0.5, 0.0), Vec3::X, 0.0, f32::INFINITY);
        assert!(along.is_none());
        let behind =
            intersect_parallelogram(&q, Vec3::new(0.5, 0.5, 1.0), Vec3::Z, 0.0, f32::INFINITY);
        assert!(behind.is_none());
        let hit =
            intersect_parallelogram(&q, Vec3::new(0.5, 0.25, 1.0), -Vec3::Z, 0.0, f32::INFINITY);
        assert_eq!(hit, Some((1.0, 0.5, 0.25)));
        assert!(Parallelogram::new(Vec3::ZERO, Vec3::X, 2.0 * Vec3::X).is_none());
    }
}
