//! Primitives the rays hit: triangles (watertight test) and analytic spheres.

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

#[derive(Clone, Copy, Debug)]
pub(crate) struct Sphere {
    pub center: Vec3,
    pub radius: f32,
}

#[derive(Clone, Copy, Debug)]
pub(crate) enum Shape {
    Triangle(Triangle),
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
