//! Small scenes: every ray tested against every primitive of a flat list,
//! eight rays at a time where the CPU has AVX2.
//!
//! A CWBVH query on the Cornell box costs 70–100 ns per ray for 1.4 node
//! tests and 3.3 primitive tests, nearly all of it latency: each test
//! waits on the one before. Tested against all 19 of the box's primitives
//! instead, eight rays at a time (a packet, one ray per AVX lane), the same
//! arithmetic is eight lanes of independent work. This is the leaf end of
//! packet tracing (Wald et al. 2001, "Interactive Rendering with Coherent
//! Ray Tracing"): in a tree this small a packet of incoherent rays would
//! visit every node anyway.
//!
//! Each lane runs the scalar tests' exact IEEE operations in the same order
//! ([`crate::shape`]), so its hit distance and surface parameters are the
//! bits of the ray tested alone. Of equally near hits the first in the
//! list's order wins, and the tree traversal of these scenes applies the
//! same rule (`bvh::flat_order`), so CPUs without AVX2, which traverse the
//! tree, return the same hits: the tree only skips primitives whose
//! (conservative) boxes a ray misses. The tests check both, ray by ray and
//! image by image.

#[cfg(target_arch = "x86_64")]
mod lanes;
#[cfg(target_arch = "x86_64")]
mod wide;

#[cfg(any(test, target_arch = "x86_64"))]
use glam::Vec3;

#[cfg(any(test, target_arch = "x86_64"))]
use crate::bvh::Hit;
use crate::shape::{Primitive, Shape, Sphere, Triangle};
#[cfg(any(test, target_arch = "x86_64"))]
use crate::shape::{RayShear, intersect_triangle};
#[cfg(test)]
use crate::shape::{intersect_parallelogram, intersect_sphere};

#[cfg(target_arch = "x86_64")]
pub(crate) use lanes::{Avx2, F8, F8x3, LANES, Lanes3, M8};

/// Scenes of at most this many primitives are traced against a flat list
/// of them ([`FlatGeometry`]); larger ones through the tree. Measured on
/// the Cornell box with k small cubes added (one thread, 256², 32 spp,
/// three alternations, M samples/s, packets vs tree): 31 primitives
/// 1.12–1.25 vs 0.84–1.19, 43 primitives 0.91–1.14 vs 0.70–0.86, 55
/// primitives 0.99–1.02 vs 0.91–0.98, 67 primitives 0.62–1.00 vs
/// 0.96–0.99: the break-even lies near 60.
pub(crate) const FLAT_MAX_PRIMITIVES: usize = 48;

/// A small scene's primitives by kind: parallelograms first, then
/// triangles, then spheres, each kind in the geometry's order.
#[derive(Clone, Debug)]
#[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
pub(crate) struct FlatGeometry {
    parallelograms: Vec<(crate::shape::Parallelogram, u32)>,
    /// The parallelograms again, two by two, for the AVX-512 tests (an
    /// odd last one is tested alone).
    #[cfg(target_arch = "x86_64")]
    pairs: Vec<wide::ParallelogramPair>,
    triangles: Vec<(Triangle, u32)>,
    spheres: Vec<(Sphere, u32)>,
}

impl FlatGeometry {
    /// The flat list of `primitives` (in the geometry's order; each entry
    /// keeps its index there), or `None` when there are too many for
    /// testing them all to pay.
    pub(crate) fn new(primitives: &[Primitive]) -> Option<FlatGeometry> {
        if primitives.len() > FLAT_MAX_PRIMITIVES {
            return None;
        }
        let mut flat = FlatGeometry {
            parallelograms: Vec::new(),
            #[cfg(target_arch = "x86_64")]
            pairs: Vec::new(),
            triangles: Vec::new(),
            spheres: Vec::new(),
        };
        for (index, prim) in primitives.iter().enumerate() {
            let index = index as u32;
            match prim.shape {
                Shape::Parallelogram(q) => flat.parallelograms.push((q, index)),
                Shape::Triangle(t) => flat.triangles.push((t, index)),
                Shape::Sphere(s) => flat.spheres.push((s, index)),
            }
        }
        #[cfg(target_arch = "x86_64")]
        {
            flat.pairs = flat
                .parallelograms
                .chunks_exact(2)
                .map(|two| wide::ParallelogramPair::new(&two[0], &two[1]))
                .collect();
        }
        Some(flat)
    }

    /// Closest hit along `org + t·dir`, t in (0, tmax), one ray alone: the
    /// rule a packet lane follows, spelled out (for tests).
    #[cfg(test)]
    pub(crate) fn closest_hit(&self, org: Vec3, dir: Vec3, tmax: f32) -> Option<Hit> {
        let dir = dir + Vec3::ZERO; // as a packet lane holds it
        let mut best: Option<Hit> = None;
        let mut t_best = tmax;
        #[inline(always)]
        fn keep(best: &mut Option<Hit>, t_best: &mut f32, hit: Option<(f32, f32, f32)>, prim: u32) {
            if let Some((t, b1, b2)) = hit {
                *t_best = t;
                *best = Some(Hit { t, prim, b1, b2 });
            }
        }
        for (q, prim) in &self.parallelograms {
            let hit = intersect_parallelogram(q, org, dir, 0.0, t_best);
            keep(&mut best, &mut t_best, hit, *prim);
        }
        if !self.triangles.is_empty() {
            let shear = RayShear::new(org, dir);
            for (t, prim) in &self.triangles {
                let hit = intersect_triangle(t, &shear, 0.0, t_best);
                keep(&mut best, &mut t_best, hit, *prim);
            }
        }
        for (s, prim) in &self.spheres {
            let hit = intersect_sphere(s, org, dir, 0.0, t_best).map(|t| (t, 0.0, 0.0));
            keep(&mut best, &mut t_best, hit, *prim);
        }
        best
    }

    /// Whether anything blocks `org + t·dir` for t in (0, tmax), one ray
    /// alone (for tests).
    #[cfg(test)]
    pub(crate) fn occluded(&self, org: Vec3, dir: Vec3, tmax: f32) -> bool {
        let dir = dir + Vec3::ZERO;
        self.parallelograms
            .iter()
            .any(|(q, _)| intersect_parallelogram(q, org, dir, 0.0, tmax).is_some())
            || (!self.triangles.is_empty() && {
                let shear = RayShear::new(org, dir);
                self.triangles
                    .iter()
                    .any(|(t, _)| intersect_triangle(t, &shear, 0.0, tmax).is_some())
            })
            || self
                .spheres
                .iter()
                .any(|(s, _)| intersect_sphere(s, org, dir, 0.0, tmax).is_some())
    }
}

/// Eight rays, one per lane, in SoA layout. A lane whose `tmax` is 0 is
/// empty: no hit distance t > 0 is below it, so it hits nothing.
#[cfg(target_arch = "x86_64")]
#[derive(Clone, Copy, Debug)]
pub(crate) struct RayPacket {
    /// x, y, z of the origins.
    org: [[f32; LANES]; 3],
    /// x, y, z of the (unit) directions, −0 components made +0 as for a
    /// ray alone.
    dir: [[f32; LANES]; 3],
    tmax: [f32; LANES],
}

#[cfg(target_arch = "x86_64")]
impl Default for RayPacket {
    fn default() -> Self {
        RayPacket {
            org: [[0.0; LANES]; 3],
            dir: [[0.0; LANES]; 3],
            tmax: [0.0; LANES],
        }
    }
}

#[cfg(target_arch = "x86_64")]
impl RayPacket {
    /// Puts the ray `org + t·dir`, t in (0, tmax), into `lane`.
    #[inline(always)]
    pub(crate) fn set(&mut self, lane: usize, org: Vec3, dir: Vec3, tmax: f32) {
        let dir = dir + Vec3::ZERO;
        for axis in 0..3 {
            self.org[axis][lane] = org[axis];
            self.dir[axis][lane] = dir[axis];
        }
        self.tmax[lane] = tmax;
    }

    /// Puts the rays `org + t·dir`, t in (0, tmax), into the lanes `which`
    /// (a `tmax` of 0 empties one), as [`set`](Self::set) does lane by lane.
    #[inline(always)]
    pub(crate) fn put(&mut self, avx: Avx2, which: M8, org: F8x3, dir: F8x3, tmax: F8) {
        let zero = avx.splat(0.0);
        for axis in 0..3 {
            which
                .select(org.0[axis], avx.load(&self.org[axis]))
                .store(&mut self.org[axis]);
            which
                .select(dir.0[axis] + zero, avx.load(&self.dir[axis]))
                .store(&mut self.dir[axis]);
        }
        which
            .select(tmax, avx.load(&self.tmax))
            .store(&mut self.tmax);
    }

    /// Empties `lane`.
    #[inline(always)]
    pub(crate) fn clear(&mut self, lane: usize) {
        self.tmax[lane] = 0.0;
    }

    /// Whether `lane` holds a ray.
    #[inline(always)]
    pub(crate) fn is_set(&self, lane: usize) -> bool {
        self.tmax[lane] > 0.0
    }

    /// The ray in `lane`: origin, direction, tmax.
    #[inline(always)]
    fn ray(&self, lane: usize) -> (Vec3, Vec3, f32) {
        let at = |v: &[[f32; LANES]; 3]| Vec3::new(v[0][lane], v[1][lane], v[2][lane]);
        (at(&self.org), at(&self.dir), self.tmax[lane])
    }
}

/// The closest hits of a packet's rays.
#[cfg(target_arch = "x86_64")]
#[derive(Clone, Copy, Debug)]
pub(crate) struct PacketHits {
    t: [f32; LANES],
    prim: [u32; LANES],
    b1: [f32; LANES],
    b2: [f32; LANES],
}

#[cfg(target_arch = "x86_64")]
impl PacketHits {
    const MISS: u32 = u32::MAX;

    /// Lane `l`'s hit, `None` where it hit nothing (or was empty).
    #[inline(always)]
    pub(crate) fn get(&self, l: usize) -> Option<Hit> {
        (self.prim[l] != Self::MISS).then(|| Hit {
            t: self.t[l],
            prim: self.prim[l],
            b1: self.b1[l],
            b2: self.b2[l],
        })
    }
}

/// A packet's rays and nearest hits so far, in registers. `ANY`: only
/// whether each ray hits something is wanted (shadow rays), so a hit is
/// recorded in `found` alone and `t` stays the ray's tmax: a lane's first
/// hit below tmax decides it, whatever later primitives would find.
#[cfg(target_arch = "x86_64")]
struct Lanes<const ANY: bool> {
    avx: Avx2,
    org: [F8; 3],
    dir: [F8; 3],
    /// The nearest hit so far, or the ray's tmax.
    t: F8,
    /// Primitive indices (`u32` bits), [`PacketHits::MISS`] where none yet.
    prim: F8,
    b1: F8,
    b2: F8,
    /// Lanes with a hit.
    found: M8,
}

#[cfg(target_arch = "x86_64")]
impl<const ANY: bool> Lanes<ANY> {
    #[inline(always)]
    fn new(avx: Avx2, rays: &RayPacket) -> Lanes<ANY> {
        let load = |v: &[[f32; LANES]; 3]| [avx.load(&v[0]), avx.load(&v[1]), avx.load(&v[2])];
        Lanes {
            avx,
            org: load(&rays.org),
            dir: load(&rays.dir),
            t: avx.load(&rays.tmax),
            prim: avx.splat(f32::from_bits(PacketHits::MISS)),
            b1: avx.splat(0.0),
            b2: avx.splat(0.0),
            found: avx.mask(0),
        }
    }

    /// Keeps the new hits where `hit`.
    #[inline(always)]
    fn keep(&mut self, hit: M8, t: F8, prim: u32, b1: F8, b2: F8) {
        if ANY {
            self.found = self.found | hit;
            return;
        }
        self.t = hit.select(t, self.t);
        self.prim = hit.select_bits(prim, self.prim);
        self.b1 = hit.select(b1, self.b1);
        self.b2 = hit.select(b2, self.b2);
        self.found = self.found | hit;
    }

    fn hits(&self) -> PacketHits {
        let mut out = PacketHits {
            t: [0.0; LANES],
            prim: [0; LANES],
            b1: [0.0; LANES],
            b2: [0.0; LANES],
        };
        let mut prim = [0.0; LANES];
        self.t.store(&mut out.t);
        self.prim.store(&mut prim);
        self.b1.store(&mut out.b1);
        self.b2.store(&mut out.b2);
        out.prim = prim.map(f32::to_bits);
        out
    }

    /// `shape::intersect_parallelogram` in each lane, for hits nearer than so far.
    #[inline(always)]
    fn parallelogram(&mut self, q: &crate::shape::Parallelogram, index: u32) {
        let avx = self.avx;
        let (corner, n, a1, a2) = q.parts();
        let dot = |a: Vec3, b: &[F8; 3]| {
            avx.splat(a.x) * b[0] + avx.splat(a.y) * b[1] + avx.splat(a.z) * b[2]
        };
        let rel = [
            avx.splat(corner.x) - self.org[0],
            avx.splat(corner.y) - self.org[1],
            avx.splat(corner.z) - self.org[2],
        ];
        let t = dot(n, &rel) / dot(n, &self.dir);
        let ahead = t.gt(avx.splat(0.0)) & t.lt(self.t);
        if ANY && ahead.bits() == 0 {
            // See `Lanes::parallelogram_pair`: no lane's segment crosses the plane.
            return;
        }
        let h = [
            self.dir[0] * t - rel[0],
            self.dir[1] * t - rel[1],
            self.dir[2] * t - rel[2],
        ];
        let (u, v) = (dot(a1, &h), dot(a2, &h));
        let (lo, hi) = (
            avx.splat(-crate::shape::EDGE_SLACK),
            avx.splat(1.0 + crate::shape::EDGE_SLACK),
        );
        let hit = ahead & u.ge(lo) & u.le(hi) & v.ge(lo) & v.le(hi);
        self.keep(hit, t, index, u, v);
    }

    /// `shape::intersect_triangle` in each lane, for hits nearer than so far.
    /// Lanes where an edge function comes out exactly 0 are redone by the
    /// scalar test, which decides them in double precision.
    #[inline(always)]
    fn triangle(&mut self, shear: &Shear, rays: &RayPacket, tri: &Triangle, index: u32) {
        let avx = self.avx;
        let [ax, ay, az] = shear.transform(self, tri.p[0]);
        let [bx, by, bz] = shear.transform(self, tri.p[1]);
        let [cx, cy, cz] = shear.transform(self, tri.p[2]);
        let u = cx * by - cy * bx;
        let v = ax * cy - ay * cx;
        let w = bx * ay - by * ax;
        let zero = avx.splat(0.0);
        let on_edge = u.eq(zero) | v.eq(zero) | w.eq(zero);
        let outside =
            (u.lt(zero) | v.lt(zero) | w.lt(zero)) & (u.gt(zero) | v.gt(zero) | w.gt(zero));
        let det = u + v + w;
        let t = (u * az + v * bz + w * cz) / det;
        let hit = !(on_edge | outside | det.eq(zero)) & t.gt(zero) & t.lt(self.t);
        self.keep(hit, t, index, v / det, w / det);
        let mut edges = on_edge.bits();
        while edges != 0 {
            let l = edges.trailing_zeros() as usize;
            edges &= edges - 1;
            self.triangle_lane(rays, tri, index, l);
        }
    }

    /// The scalar triangle test for lane `l` alone.
    #[cold]
    fn triangle_lane(&mut self, rays: &RayPacket, tri: &Triangle, index: u32, l: usize) {
        let (org, dir, _) = rays.ray(l);
        let mut t_now = [0.0; LANES];
        self.t.store(&mut t_now);
        if let Some((t, b1, b2)) = intersect_triangle(tri, &RayShear::new(org, dir), 0.0, t_now[l])
        {
            let avx = self.avx;
            self.keep(
                avx.mask(1 << l),
                avx.splat(t),
                index,
                avx.splat(b1),
                avx.splat(b2),
            );
        }
    }

    /// `shape::intersect_sphere` in each lane, for hits nearer than so far.
    #[inline(always)]
    fn sphere(&mut self, s: &Sphere, index: u32) {
        let avx = self.avx;
        let c = s.center;
        let r2 = avx.splat(s.radius * s.radius);
        let f = [
            self.org[0] - avx.splat(c.x),
            self.org[1] - avx.splat(c.y),
            self.org[2] - avx.splat(c.z),
        ];
        let d = self.dir;
        let b = -(f[0] * d[0] + f[1] * d[1] + f[2] * d[2]);
        let m = [f[0] + b * d[0], f[1] + b * d[1], f[2] + b * d[2]];
        let disc = r2 - (m[0] * m[0] + m[1] * m[1] + m[2] * m[2]);
        let cc = (f[0] * f[0] + f[1] * f[1] + f[2] * f[2]) - r2;
        // `f32::signum` for every b that is not NaN (a NaN b gives a NaN q either way).
        let q = b + b.sign() * disc.sqrt();
        let a = cc / q;
        let a_first = a.lt(q);
        let (t0, t1) = (a_first.select(a, q), a_first.select(q, a));
        let zero = avx.splat(0.0);
        let t0_in = t0.gt(zero) & t0.lt(self.t);
        let t1_in = t1.gt(zero) & t1.lt(self.t);
        let hit = !(disc.lt(zero) | q.eq(zero)) & (t0_in | t1_in);
        let t = t0_in.select(t0, t1);
        self.keep(hit, t, index, zero, zero);
    }
}

/// The rays' triangle set-up ([`RayShear`]) per lane: coefficient j of
/// row i of the shear at `rows[3 * i + j]`.
#[cfg(target_arch = "x86_64")]
struct Shear {
    rows: [F8; 9],
}

#[cfg(target_arch = "x86_64")]
impl Shear {
    /// [`RayShear::new`] in each lane, without its branches (incoherent
    /// rays would mispredict them): the same axis choice and the same rows,
    /// each entry computed as glam computes `e(kx) − sx·e(kz)` and
    /// `sz·e(kz)`, so that zeros keep their signs.
    #[inline(always)]
    fn new<const ANY: bool>(lanes: &Lanes<ANY>) -> Shear {
        let avx = lanes.avx;
        let d = lanes.dir;
        let a = [d[0].abs(), d[1].abs(), d[2].abs()];
        // kz: the axis of the largest |d|, ties as `RayShear::new` breaks them.
        let x_over_y = a[0].gt(a[1]);
        let kz0 = x_over_y & a[0].gt(a[2]);
        let kz1 = !x_over_y & a[1].gt(a[2]);
        let kz2 = !(kz0 | kz1);
        let kz_is = [kz0, kz1, kz2];
        // kx = kz + 1, ky = kx + 1 (mod 3), swapped where d[kz] < 0.
        let kx0_is = [kz2, kz0, kz1];
        let ky0_is = [kz1, kz2, kz0];
        let pick = |m: &[M8; 3]| m[0].select(d[0], m[1].select(d[1], d[2]));
        let dkz = pick(&kz_is);
        let negative = dkz.lt(avx.splat(0.0));
        let swap = |a: M8, b: M8| (negative & b) | (!negative & a);
        let kx_is = [
            swap(kx0_is[0], ky0_is[0]),
            swap(kx0_is[1], ky0_is[1]),
            swap(kx0_is[2], ky0_is[2]),
        ];
        let ky_is = [
            swap(ky0_is[0], kx0_is[0]),
            swap(ky0_is[1], kx0_is[1]),
            swap(ky0_is[2], kx0_is[2]),
        ];
        let (sx, sy, sz) = (pick(&kx_is) / dkz, pick(&ky_is) / dkz, avx.splat(1.0) / dkz);
        let e = |m: M8| m.select(avx.splat(1.0), avx.splat(0.0));
        let mut rows = [avx.splat(0.0); 9];
        for i in 0..3 {
            rows[i] = e(kx_is[i]) - sx * e(kz_is[i]);
            rows[3 + i] = e(ky_is[i]) - sy * e(kz_is[i]);
            rows[6 + i] = sz * e(kz_is[i]);
        }
        Shear { rows }
    }

    /// `shear · (p − org)` per lane, as glam's `Mat3A * Vec3A` rounds it:
    /// ((m₀·x + m₁·y) + m₂·z) per row.
    #[inline(always)]
    fn transform<const ANY: bool>(&self, lanes: &Lanes<ANY>, p: Vec3) -> [F8; 3] {
        let avx = lanes.avx;
        let d = [
            avx.splat(p.x) - lanes.org[0],
            avx.splat(p.y) - lanes.org[1],
            avx.splat(p.z) - lanes.org[2],
        ];
        let row = |i: usize| {
            self.rows[3 * i] * d[0] + self.rows[3 * i + 1] * d[1] + self.rows[3 * i + 2] * d[2]
        };
        [row(0), row(1), row(2)]
    }
}

#[cfg(target_arch = "x86_64")]
impl FlatGeometry {
    /// The closest hit of each ray of the packet. On CPUs with AVX-512 the
    /// tests run in a copy compiled for it ([`closest_hits_avx512`]).
    ///
    /// [`closest_hits_avx512`]: Self::closest_hits_avx512
    #[inline(always)]
    pub(crate) fn closest_hits(&self, avx: Avx2, rays: &RayPacket) -> PacketHits {
        if avx.has_avx512() {
            // SAFETY: the token says the CPU has these AVX-512 subsets.
            return unsafe { self.closest_hits_avx512(avx, rays) };
        }
        self.closest_hits_avx2(avx, rays)
    }

    /// [`closest_hits`](Self::closest_hits) with AVX-512 F, VL, BW and DQ
    /// enabled: parallelograms two at a time in 16 lanes ([`wide`]), the
    /// rest in the same eight-lane operations, for which LLVM then has 32
    /// vector registers, compares into mask registers and three-input
    /// logic (`vpternlogd`), so each primitive's test takes fewer
    /// instructions. The same IEEE operations (no FMA), so the same bits.
    /// Out of line: a function with more features cannot be inlined into
    /// the render loop's AVX2 copy (the call costs nothing measurable: the
    /// AVX2 tests out of line were level with them inline). The whole
    /// render loop compiled with AVX-512 was 4 % slower.
    #[inline(never)]
    #[target_feature(
        enable = "sse3,ssse3,sse4.1,sse4.2,popcnt,avx,avx2,avx512f,avx512vl,avx512bw,avx512dq"
    )]
    fn closest_hits_avx512(&self, avx: Avx2, rays: &RayPacket) -> PacketHits {
        self.closest_hits_in::<true>(avx, rays)
    }

    #[inline(always)]
    fn closest_hits_avx2(&self, avx: Avx2, rays: &RayPacket) -> PacketHits {
        self.closest_hits_in::<false>(avx, rays)
    }

    /// `WIDE`: with the parallelograms' AVX-512 pair tests.
    #[inline(always)]
    fn closest_hits_in<const WIDE: bool>(&self, avx: Avx2, rays: &RayPacket) -> PacketHits {
        let mut lanes = Lanes::<false>::new(avx, rays);
        self.trace::<false, WIDE>(&mut lanes, rays, u32::MAX);
        let hits = lanes.hits();
        avx.zero_upper();
        hits
    }

    /// Which rays of the packet something blocks, as a bit per lane (empty
    /// lanes are not blocked). Dispatched as [`closest_hits`](Self::closest_hits).
    #[inline(always)]
    pub(crate) fn occluded_packet(&self, avx: Avx2, rays: &RayPacket) -> u32 {
        if avx.has_avx512() {
            // SAFETY: the token says the CPU has these AVX-512 subsets.
            return unsafe { self.occluded_packet_avx512(avx, rays) };
        }
        self.occluded_packet_avx2(avx, rays)
    }

    /// See [`closest_hits_avx512`](Self::closest_hits_avx512).
    #[inline(never)]
    #[target_feature(
        enable = "sse3,ssse3,sse4.1,sse4.2,popcnt,avx,avx2,avx512f,avx512vl,avx512bw,avx512dq"
    )]
    fn occluded_packet_avx512(&self, avx: Avx2, rays: &RayPacket) -> u32 {
        self.occluded_packet_in::<true>(avx, rays)
    }

    #[inline(always)]
    fn occluded_packet_avx2(&self, avx: Avx2, rays: &RayPacket) -> u32 {
        self.occluded_packet_in::<false>(avx, rays)
    }

    #[inline(always)]
    fn occluded_packet_in<const WIDE: bool>(&self, avx: Avx2, rays: &RayPacket) -> u32 {
        let mut lanes = Lanes::<true>::new(avx, rays);
        let wanted = lanes.t.gt(avx.splat(0.0)).bits();
        self.trace::<true, WIDE>(&mut lanes, rays, wanted);
        let blocked = lanes.found.bits();
        avx.zero_upper();
        blocked
    }

    /// Every primitive against every ray, in the order of
    /// [`closest_hit`](Self::closest_hit); stops once the lanes with a hit
    /// are `enough`. `WIDE` (only in the AVX-512 copies): parallelograms
    /// two at a time ([`wide`]).
    #[inline(always)]
    fn trace<const ANY: bool, const WIDE: bool>(
        &self,
        lanes: &mut Lanes<ANY>,
        rays: &RayPacket,
        enough: u32,
    ) {
        let alone = if WIDE {
            for pair in &self.pairs {
                // SAFETY: `WIDE` only in the copies compiled for AVX-512,
                // which run only where the CPU has it.
                unsafe { lanes.parallelogram_pair(pair) };
                if lanes.found.bits() == enough {
                    return;
                }
            }
            &self.parallelograms[2 * self.pairs.len()..]
        } else {
            &self.parallelograms[..]
        };
        for (q, index) in alone {
            lanes.parallelogram(q, *index);
            if lanes.found.bits() == enough {
                return;
            }
        }
        if !self.triangles.is_empty() {
            let shear = Shear::new(lanes);
            for (t, index) in &self.triangles {
                lanes.triangle(&shear, rays, t, *index);
                if lanes.found.bits() == enough {
                    return;
                }
            }
        }
        for (s, index) in &self.spheres {
            lanes.sphere(s, *index);
            if lanes.found.bits() == enough {
                return;
            }
        }
    }
}

#[cfg(test)]
// Tests may take the platform's maths library (clippy.toml).
#[allow(clippy::disallowed_methods)]
pub(crate) mod tests {
    use super::*;
    use crate::bvh::Geometry;
    use crate::scene::{Scene, SceneDesc};

    /// The AVX2 token, or `None` with a note on stderr: on a CPU without
    /// AVX2 no packet code runs (renders take the tree), so a packet test
    /// has nothing there to check. The tree-against-flat-list test runs
    /// everywhere.
    #[cfg(target_arch = "x86_64")]
    pub(crate) fn avx2_or_say_why_not() -> Option<Avx2> {
        let avx = Avx2::detect();
        if avx.is_none() {
            eprintln!(
                "no AVX2 on this CPU: its renders never run packets, so this test checks nothing here"
            );
        }
        avx
    }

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

    /// Rays from inside and around the box of `scene`, some with a finite
    /// tmax (shadow rays), some axis-aligned (−0 and +0 components), some
    /// exactly along the edges of the Cornell box's walls.
    fn rays(count: usize) -> Vec<(Vec3, Vec3, f32)> {
        let mut s = 7u64;
        (0..count)
            .map(|i| {
                let org = Vec3::new(
                    uniform(&mut s) * 2.4 - 1.2,
                    uniform(&mut s) * 2.4 - 1.2,
                    uniform(&mut s) * 2.4 - 1.2,
                );
                let (org, dir) = match i % 17 {
                    0 => (org, Vec3::new(-0.0, 1.0, 0.0)),
                    1 => (org, Vec3::new(0.0, -0.0, -1.0)),
                    2 => (
                        Vec3::new(0.0, 0.0, 3.9),
                        (Vec3::new(1.0, 1.0, -1.0) - Vec3::new(0.0, 0.0, 3.9)).normalize(),
                    ),
                    _ => (org, unit(&mut s)),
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

    /// A hit as comparable bits: distance, primitive, surface parameters.
    fn key(h: Option<Hit>) -> Option<(u32, u32, u32, u32)> {
        h.map(|h| (h.t.to_bits(), h.prim, h.b1.to_bits(), h.b2.to_bits()))
    }

    /// The Cornell boxes (one with a sphere and triangles of its light):
    /// their tree and their flat list.
    fn scenes() -> Vec<Geometry> {
        ["cornell-box", "cornell-seed"]
            .map(|name| {
                Scene::build(&SceneDesc::builtin(name).unwrap())
                    .unwrap()
                    .geometry
            })
            .into()
    }

    #[test]
    fn the_tree_finds_the_hit_the_flat_list_finds_even_among_equally_near_ones() {
        for geometry in scenes() {
            let flat = FlatGeometry::new(geometry.primitives()).expect("the Cornell box is small");
            let mut scratch = geometry.scratch();
            let mut hits = 0;
            for (o, d, tmax) in rays(20_000) {
                let tree = geometry.intersect(o, d, tmax, &mut scratch);
                hits += tree.is_some() as usize;
                assert_eq!(
                    key(tree),
                    key(flat.closest_hit(o, d, tmax)),
                    "{o} {d} {tmax}"
                );
                assert_eq!(
                    geometry.occluded(o, d, tmax, &mut scratch),
                    flat.occluded(o, d, tmax),
                    "{o} {d} {tmax}"
                );
            }
            assert!(
                hits > 10_000,
                "{hits} hits: the rays should mostly hit the box"
            );
        }
    }

    #[test]
    fn rays_into_the_rooms_corner_meet_equally_near_walls() {
        // What the tie rule is for: without it the tree's order would pick
        // one of these walls and the flat list another (the test above
        // aims every 17th ray here).
        let geometry = &scenes()[0];
        let org = Vec3::new(0.0, 0.0, 3.9);
        let dir = (Vec3::new(1.0, 1.0, -1.0) - org).normalize();
        let hits: Vec<f32> = geometry
            .primitives()
            .iter()
            .filter_map(|p| match p.shape {
                Shape::Parallelogram(q) => {
                    intersect_parallelogram(&q, org, dir, 0.0, f32::INFINITY)
                }
                _ => None,
            })
            .map(|h| h.0)
            .collect();
        let nearest = hits.iter().copied().fold(f32::INFINITY, f32::min);
        assert!(
            hits.iter().filter(|&&t| t == nearest).count() >= 2,
            "{hits:?}"
        );
    }

    #[cfg(target_arch = "x86_64")]
    #[test]
    fn a_packet_hits_what_its_rays_hit_alone() {
        let Some(avx) = avx2_or_say_why_not() else {
            return;
        };
        // Both copies of the tests where the CPU has AVX-512.
        for avx in [avx, avx.without_avx512()] {
            hits_alone(avx);
        }
    }

    #[cfg(target_arch = "x86_64")]
    fn hits_alone(avx: Avx2) {
        for geometry in scenes() {
            let flat = FlatGeometry::new(geometry.primitives()).unwrap();
            for chunk in rays(20_000).chunks(LANES) {
                let mut packet = RayPacket::default();
                for (l, &(o, d, tmax)) in chunk.iter().enumerate() {
                    packet.set(l, o, d, tmax);
                }
                let got = flat.closest_hits(avx, &packet);
                let blocked = flat.occluded_packet(avx, &packet);
                for (l, &(o, d, tmax)) in chunk.iter().enumerate() {
                    let alone = flat.closest_hit(o, d, tmax);
                    assert_eq!(key(got.get(l)), key(alone), "{o} {d} {tmax}");
                    assert_eq!(
                        blocked >> l & 1 == 1,
                        flat.occluded(o, d, tmax),
                        "{o} {d} {tmax}"
                    );
                }
            }
        }
    }

    #[cfg(target_arch = "x86_64")]
    #[test]
    fn empty_lanes_hit_nothing_and_are_never_blocked() {
        let Some(avx) = avx2_or_say_why_not() else {
            return;
        };
        let geometry = &scenes()[0];
        let flat = FlatGeometry::new(geometry.primitives()).unwrap();
        let mut packet = RayPacket::default();
        packet.set(3, Vec3::new(0.0, 0.0, 3.9), Vec3::NEG_Z, f32::INFINITY);
        for avx in [avx, avx.without_avx512()] {
            let hits = flat.closest_hits(avx, &packet);
            for l in 0..LANES {
                assert_eq!(hits.get(l).is_some(), l == 3);
            }
            assert_eq!(flat.occluded_packet(avx, &packet), 1 << 3);
        }
    }

    #[test]
    fn only_small_scenes_get_a_flat_list() {
        let geometry = &scenes()[0];
        assert!(FlatGeometry::new(geometry.primitives()).is_some());
        let many = vec![geometry.primitives()[0]; FLAT_MAX_PRIMITIVES + 1];
        assert!(FlatGeometry::new(&many).is_none());
    }
}
