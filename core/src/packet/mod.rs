//! Ray packets: eight rays traced together, one per SIMD lane, against
//! every primitive of a small scene.
//!
//! A CWBVH query on the Cornell box costs 70–100 ns per ray for 1.4 node
//! tests and 3.3 primitive tests, nearly all of it latency: each test
//! waits on the one before. Tested against all 20 of the box's primitives
//! instead, eight rays at a time, the same arithmetic fills eight lanes of
//! independent work. This is the leaf end of packet tracing (Wald et al.
//! 2001, "Interactive Rendering with Coherent Ray Tracing"): in a tree this
//! small a packet of incoherent rays would visit every node anyway.
//!
//! Each lane runs the scalar tests' exact IEEE operations in the same order
//! ([`crate::shape`]), so a ray's hit distance and surface parameters are
//! the same bits as one traced alone; only which of two primitives at
//! exactly the same distance wins can differ from the tree's order, and
//! here it is fixed by the list's order.

mod lanes;

use glam::Vec3;

pub(crate) use lanes::LANES;
use lanes::{F8, M8};

use crate::shape::{EDGE_SLACK, Primitive, RayShear, Shape, Sphere, Triangle, intersect_triangle};

/// Scenes of at most this many primitives are traced in packets against a
/// flat list of them ([`FlatGeometry`]); larger ones through the tree.
pub(crate) const FLAT_MAX_PRIMITIVES: usize = 32;

/// Eight rays in SoA layout. A lane whose `tmax` is 0 is empty: no hit
/// distance t > 0 is below it, so it hits nothing.
#[derive(Clone, Copy, Debug)]
pub(crate) struct RayPacket {
    /// x, y, z of the origins.
    org: [F8; 3],
    /// x, y, z of the (unit) directions, −0 components made +0 as the
    /// tree's traversal makes them (`bvh::positive_zeros`).
    dir: [F8; 3],
    tmax: F8,
}

impl Default for RayPacket {
    fn default() -> Self {
        RayPacket {
            org: [F8::splat(0.0); 3],
            dir: [F8::splat(0.0); 3],
            tmax: F8::splat(0.0),
        }
    }
}

impl RayPacket {
    /// Puts the ray `org + t·dir`, t in (0, tmax), into `lane`.
    #[inline(always)]
    pub(crate) fn set(&mut self, lane: usize, org: Vec3, dir: Vec3, tmax: f32) {
        let dir = dir + Vec3::ZERO;
        for axis in 0..3 {
            self.org[axis].set_lane(lane, org[axis]);
            self.dir[axis].set_lane(lane, dir[axis]);
        }
        self.tmax.set_lane(lane, tmax);
    }

    /// Empties `lane`.
    #[inline(always)]
    pub(crate) fn clear(&mut self, lane: usize) {
        self.tmax.set_lane(lane, 0.0);
    }

    /// Whether `lane` holds a ray.
    #[inline(always)]
    pub(crate) fn is_set(&self, lane: usize) -> bool {
        self.tmax.lane(lane) > 0.0
    }

    /// The ray in `lane`: origin, direction, tmax.
    #[inline(always)]
    pub(crate) fn ray(&self, lane: usize) -> (Vec3, Vec3, f32) {
        let at = |v: &[F8; 3]| Vec3::new(v[0].lane(lane), v[1].lane(lane), v[2].lane(lane));
        (at(&self.org), at(&self.dir), self.tmax.lane(lane))
    }
}

/// The closest hits of a packet's rays; `prim` is [`PacketHits::MISS`]
/// where a lane hit nothing (or was empty).
#[derive(Clone, Copy, Debug)]
pub(crate) struct PacketHits {
    t: F8,
    prim: [u32; LANES],
    /// As [`crate::bvh::Hit`]'s.
    b1: F8,
    b2: F8,
}

impl PacketHits {
    pub(crate) const MISS: u32 = u32::MAX;

    fn none(tmax: F8) -> PacketHits {
        PacketHits {
            t: tmax,
            prim: [Self::MISS; LANES],
            b1: F8::splat(0.0),
            b2: F8::splat(0.0),
        }
    }

    /// Lane `l`'s hit: distance, primitive, surface parameters.
    #[inline(always)]
    pub(crate) fn get(&self, l: usize) -> Option<(f32, u32, f32, f32)> {
        (self.prim[l] != Self::MISS).then(|| {
            (
                self.t.lane(l),
                self.prim[l],
                self.b1.lane(l),
                self.b2.lane(l),
            )
        })
    }

    /// Keeps the new hits where `hit`.
    #[inline(always)]
    fn keep(&mut self, hit: M8, t: F8, prim: u32, b1: F8, b2: F8) {
        self.t = hit.select(t, self.t);
        let bits = hit.bits();
        for (l, p) in self.prim.iter_mut().enumerate() {
            if bits >> l & 1 != 0 {
                *p = prim;
            }
        }
        self.b1 = hit.select(b1, self.b1);
        self.b2 = hit.select(b2, self.b2);
    }

    fn hit_mask(&self) -> u32 {
        (0..LANES).fold(0, |m, l| m | (((self.prim[l] != Self::MISS) as u32) << l))
    }
}

/// A parallelogram's constants (see [`crate::shape::Parallelogram`]).
#[derive(Clone, Copy, Debug)]
struct FlatParallelogram {
    corner: Vec3,
    n: Vec3,
    a1: Vec3,
    a2: Vec3,
    /// Index into the geometry's primitives.
    index: u32,
}

#[derive(Clone, Copy, Debug)]
struct FlatTriangle {
    triangle: Triangle,
    index: u32,
}

#[derive(Clone, Copy, Debug)]
struct FlatSphere {
    sphere: Sphere,
    index: u32,
}

/// A small scene's primitives by kind, for packet tests: every ray of a
/// packet meets every primitive, parallelograms first, then triangles, then
/// spheres, each kind in the geometry's order.
#[derive(Clone, Debug)]
pub(crate) struct FlatGeometry {
    parallelograms: Vec<FlatParallelogram>,
    triangles: Vec<FlatTriangle>,
    spheres: Vec<FlatSphere>,
}

/// The rays' triangle set-up ([`RayShear`]) in SoA layout: coefficient j
/// of row i of the shear at `rows[3 * i + j]`.
struct PacketShear {
    rows: [F8; 9],
}

impl PacketShear {
    /// [`RayShear::new`] in each lane, without its branches (incoherent
    /// rays would mispredict them): the same axis choice and the same rows,
    /// each entry computed as glam computes `e(kx) − sx·e(kz)` and
    /// `sz·e(kz)`, so that zeros keep their signs.
    #[inline(always)]
    fn new(r: &RayPacket) -> PacketShear {
        let [dx, dy, dz] = r.dir;
        let (ax, ay, az) = (dx.abs(), dy.abs(), dz.abs());
        // kz: the axis of the largest |d|, ties as `RayShear::new` breaks them.
        let x_over_y = ax.gt(ay);
        let kz0 = x_over_y & ax.gt(az);
        let kz1 = !x_over_y & ay.gt(az);
        let kz2 = !kz0 & !kz1;
        let kz_is = [kz0, kz1, kz2];
        // kx = kz + 1, ky = kx + 1 (mod 3), swapped where d[kz] < 0.
        let kx0_is = [kz2, kz0, kz1];
        let ky0_is = [kz1, kz2, kz0];
        let pick = |m: [M8; 3], v: [F8; 3]| m[0].select(v[0], m[1].select(v[1], v[2]));
        let d = [dx, dy, dz];
        let dkz = pick(kz_is, d);
        let negative = dkz.lt(F8::splat(0.0));
        let kx_is = xyz(|i| (negative & ky0_is[i]) | (!negative & kx0_is[i]));
        let ky_is = xyz(|i| (negative & kx0_is[i]) | (!negative & ky0_is[i]));
        let (sx, sy, sz) = (
            pick(kx_is, d) / dkz,
            pick(ky_is, d) / dkz,
            F8::splat(1.0) / dkz,
        );
        let e = |m: M8| m.select(F8::splat(1.0), F8::splat(0.0));
        let mut rows = [F8::splat(0.0); 9];
        for i in 0..3 {
            rows[i] = e(kx_is[i]) - sx * e(kz_is[i]);
            rows[3 + i] = e(ky_is[i]) - sy * e(kz_is[i]);
            rows[6 + i] = sz * e(kz_is[i]);
        }
        PacketShear { rows }
    }

    /// `shear · (p − org)` per lane, as glam's `Mat3A * Vec3A` rounds it:
    /// ((m₀·x + m₁·y) + m₂·z) per row.
    #[inline(always)]
    fn transform(&self, r: &RayPacket, p: Vec3) -> [F8; 3] {
        let d = xyz(|axis| F8::splat(p[axis]) - r.org[axis]);
        xyz(|i| self.rows[3 * i] * d[0] + self.rows[3 * i + 1] * d[1] + self.rows[3 * i + 2] * d[2])
    }
}

impl FlatGeometry {
    /// The flat list of `primitives` (in the geometry's order), or `None`
    /// when there are too many for testing them all to pay.
    pub(crate) fn new(primitives: &[Primitive]) -> Option<FlatGeometry> {
        if primitives.len() > FLAT_MAX_PRIMITIVES {
            return None;
        }
        let mut flat = FlatGeometry {
            parallelograms: Vec::new(),
            triangles: Vec::new(),
            spheres: Vec::new(),
        };
        for (index, prim) in primitives.iter().enumerate() {
            let index = index as u32;
            match prim.shape {
                Shape::Parallelogram(q) => {
                    let (corner, n, a1, a2) = q.parts();
                    flat.parallelograms.push(FlatParallelogram {
                        corner,
                        n,
                        a1,
                        a2,
                        index,
                    });
                }
                Shape::Triangle(triangle) => flat.triangles.push(FlatTriangle { triangle, index }),
                Shape::Sphere(sphere) => flat.spheres.push(FlatSphere { sphere, index }),
            }
        }
        Some(flat)
    }

    /// The closest hit of each ray of the packet.
    #[inline(always)]
    pub(crate) fn closest_hits(&self, rays: &RayPacket) -> PacketHits {
        let mut best = PacketHits::none(rays.tmax);
        self.trace(rays, &mut best, |_| false);
        best
    }

    /// Which rays of the packet something blocks, as a bit per lane (empty
    /// lanes are not blocked).
    #[inline(always)]
    pub(crate) fn occluded(&self, rays: &RayPacket) -> u32 {
        let mut best = PacketHits::none(rays.tmax);
        let wanted = rays.tmax.gt(F8::splat(0.0)).bits();
        self.trace(rays, &mut best, |best| best.hit_mask() == wanted);
        best.hit_mask()
    }

    /// Every primitive against every ray, nearest hits kept in `best`;
    /// stops early once `done(best)`.
    #[inline(always)]
    fn trace(&self, rays: &RayPacket, best: &mut PacketHits, done: impl Fn(&PacketHits) -> bool) {
        for q in &self.parallelograms {
            parallelogram_lanes(q, rays, best);
            if done(best) {
                return;
            }
        }
        if !self.triangles.is_empty() {
            let shear = PacketShear::new(rays);
            for tri in &self.triangles {
                triangle_lanes(tri, rays, &shear, best);
                if done(best) {
                    return;
                }
            }
        }
        for s in &self.spheres {
            sphere_lanes(s, rays, best);
            if done(best) {
                return;
            }
        }
    }
}

/// `[f(0), f(1), f(2)]`, inlined (an array `map` was left out of line,
/// compiled for the baseline CPU).
#[inline(always)]
fn xyz<T>(f: impl Fn(usize) -> T) -> [T; 3] {
    [f(0), f(1), f(2)]
}

#[inline(always)]
fn dot(a: Vec3, b: [F8; 3]) -> F8 {
    F8::splat(a.x) * b[0] + F8::splat(a.y) * b[1] + F8::splat(a.z) * b[2]
}

/// `shape::intersect_parallelogram` in each lane, for hits nearer than `best`.
#[inline(always)]
fn parallelogram_lanes(q: &FlatParallelogram, r: &RayPacket, best: &mut PacketHits) {
    let rel = xyz(|axis| F8::splat(q.corner[axis]) - r.org[axis]);
    let t = dot(q.n, rel) / dot(q.n, r.dir);
    let h = xyz(|axis| r.dir[axis] * t - rel[axis]);
    let (u, v) = (dot(q.a1, h), dot(q.a2, h));
    let inside = |x: F8| x.ge(F8::splat(-EDGE_SLACK)) & x.le(F8::splat(1.0 + EDGE_SLACK));
    let hit = t.gt(F8::splat(0.0)) & t.lt(best.t) & inside(u) & inside(v);
    best.keep(hit, t, q.index, u, v);
}

/// `shape::intersect_triangle` in each lane, for hits nearer than `best`.
/// Lanes where an edge function comes out exactly 0 are redone by the
/// scalar test, which decides them in double precision.
#[inline(always)]
fn triangle_lanes(tri: &FlatTriangle, r: &RayPacket, shear: &PacketShear, best: &mut PacketHits) {
    let [p0, p1, p2] = tri.triangle.p;
    let [ax, ay, az] = shear.transform(r, p0);
    let [bx, by, bz] = shear.transform(r, p1);
    let [cx, cy, cz] = shear.transform(r, p2);
    let u = cx * by - cy * bx;
    let v = ax * cy - ay * cx;
    let w = bx * ay - by * ax;
    let zero = F8::splat(0.0);
    let on_edge = u.eq(zero) | v.eq(zero) | w.eq(zero);
    let outside = (u.lt(zero) | v.lt(zero) | w.lt(zero)) & (u.gt(zero) | v.gt(zero) | w.gt(zero));
    let det = u + v + w;
    let t = (u * az + v * bz + w * cz) / det;
    let hit = !on_edge & !outside & !det.eq(zero) & t.gt(zero) & t.lt(best.t);
    best.keep(hit, t, tri.index, v / det, w / det);
    let mut edges = on_edge.bits();
    while edges != 0 {
        let l = edges.trailing_zeros() as usize;
        edges &= edges - 1;
        let (org, dir, _) = r.ray(l);
        if let Some((t, b1, b2)) =
            intersect_triangle(&tri.triangle, &RayShear::new(org, dir), 0.0, best.t.lane(l))
        {
            let mut one = *best;
            one.t.set_lane(l, t);
            one.b1.set_lane(l, b1);
            one.b2.set_lane(l, b2);
            best.keep(M8::from_bits(1 << l), one.t, tri.index, one.b1, one.b2);
        }
    }
}

/// `shape::intersect_sphere` in each lane, for hits nearer than `best`.
#[inline(always)]
fn sphere_lanes(s: &FlatSphere, r: &RayPacket, best: &mut PacketHits) {
    let c = s.sphere.center;
    let r2 = F8::splat(s.sphere.radius * s.sphere.radius);
    let f = xyz(|axis| r.org[axis] - F8::splat(c[axis]));
    let b = -(f[0] * r.dir[0] + f[1] * r.dir[1] + f[2] * r.dir[2]);
    let m = xyz(|axis| f[axis] + b * r.dir[axis]);
    let disc = r2 - (m[0] * m[0] + m[1] * m[1] + m[2] * m[2]);
    let cc = (f[0] * f[0] + f[1] * f[1] + f[2] * f[2]) - r2;
    // `f32::signum` for every b that is not NaN (a NaN b gives a NaN q either way).
    let q = b + b.sign() * disc.sqrt();
    let a = cc / q;
    let a_first = a.lt(q);
    let (t0, t1) = (a_first.select(a, q), a_first.select(q, a));
    let zero = F8::splat(0.0);
    let in_range = |x: F8| x.gt(zero) & x.lt(best.t);
    let hit = !disc.lt(zero) & !q.eq(zero) & (in_range(t0) | in_range(t1));
    let t = in_range(t0).select(t0, t1);
    best.keep(hit, t, s.index, zero, zero);
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bvh::Geometry;
    use crate::scene::{Scene, SceneDesc};

    /// splitmix64 in [0, 1): test inputs.
    fn uniform(state: &mut u64) -> f32 {
        *state = state.wrapping_add(0x9e3779b97f4a7c15);
        let mut z = *state;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58476d1ce4e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d049bb133111eb);
        ((z ^ (z >> 31)) >> 40) as f32 / (1u64 << 24) as f32
    }

    fn unit(state: &mut u64) -> Vec3 {
        let z = 1.0 - 2.0 * uniform(state);
        let r = (1.0 - z * z).max(0.0).sqrt();
        let phi = std::f32::consts::TAU * uniform(state);
        Vec3::new(r * phi.cos(), r * phi.sin(), z)
    }

    /// Rays from inside and around the Cornell box, some with a finite
    /// tmax (shadow rays), some axis-aligned (−0 and +0 components).
    fn rays(count: usize) -> Vec<(Vec3, Vec3, f32)> {
        let mut s = 7u64;
        (0..count)
            .map(|i| {
                let org = Vec3::new(
                    uniform(&mut s) * 2.4 - 1.2,
                    uniform(&mut s) * 2.4 - 1.2,
                    uniform(&mut s) * 2.4 - 1.2,
                );
                let dir = match i % 17 {
                    0 => Vec3::new(-0.0, 1.0, 0.0),
                    1 => Vec3::new(0.0, -0.0, -1.0),
                    _ => unit(&mut s),
                };
                let tmax = if i % 3 == 0 {
                    uniform(&mut s) * 3.0
                } else {
                    f32::INFINITY
                };
                (org, dir, tmax)
            })
            .collect()
    }

    fn cornell() -> Geometry {
        let scene = Scene::build(&SceneDesc::builtin("cornell-box").unwrap()).unwrap();
        scene.geometry
    }

    #[test]
    fn a_packet_hits_what_its_rays_hit_one_by_one() {
        let geometry = cornell();
        let flat = FlatGeometry::new(geometry.primitives()).expect("the Cornell box is small");
        let mut scratch = geometry.scratch();
        let (mut hits, mut ties) = (0, 0);
        for chunk in rays(8000).chunks(LANES) {
            let mut packet = RayPacket::default();
            for (l, &(o, d, tmax)) in chunk.iter().enumerate() {
                packet.set(l, o, d, tmax);
            }
            let got = flat.closest_hits(&packet);
            let blocked = flat.occluded(&packet);
            for (l, &(o, d, tmax)) in chunk.iter().enumerate() {
                let want = geometry.intersect(o, d, tmax, &mut scratch);
                assert_eq!(
                    blocked & (1 << l) != 0,
                    geometry.occluded(o, d, tmax, &mut scratch),
                    "occlusion of {o} {d} {tmax}"
                );
                match (want, got.get(l)) {
                    (None, None) => {}
                    (Some(h), Some((t, prim, b1, b2))) => {
                        hits += 1;
                        assert_eq!(t.to_bits(), h.t.to_bits(), "{o} {d}");
                        if prim != h.prim {
                            // Only two primitives at exactly the same distance may differ.
                            ties += 1;
                            continue;
                        }
                        assert_eq!(b1.to_bits(), h.b1.to_bits());
                        assert_eq!(b2.to_bits(), h.b2.to_bits());
                    }
                    (want, got) => {
                        panic!("{o} {d} {tmax}: {want:?} one by one, {got:?} in a packet")
                    }
                }
            }
        }
        assert!(
            hits > 4000,
            "{hits} hits: the rays should mostly hit the box"
        );
        assert!(ties < 10, "{ties} ties");
    }

    #[test]
    fn empty_lanes_hit_nothing_and_are_never_blocked() {
        let geometry = cornell();
        let flat = FlatGeometry::new(geometry.primitives()).unwrap();
        let mut packet = RayPacket::default();
        packet.set(3, Vec3::new(0.0, 0.0, 3.9), Vec3::NEG_Z, f32::INFINITY);
        let hits = flat.closest_hits(&packet);
        for l in 0..LANES {
            assert_eq!(hits.get(l).is_some(), l == 3);
        }
        assert_eq!(flat.occluded(&packet), 1 << 3);
    }

    #[test]
    fn only_small_scenes_get_a_flat_list() {
        let geometry = cornell();
        assert!(FlatGeometry::new(geometry.primitives()).is_some());
        let many = vec![geometry.primitives()[0]; FLAT_MAX_PRIMITIVES + 1];
        assert!(FlatGeometry::new(&many).is_none());
    }
}
