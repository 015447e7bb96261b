//! The acceleration structure: an 8-wide compressed BVH (obvhs' CWBVH,
//! Ylitie et al. 2017) over all primitives, with the primitives stored in
//! BVH leaf order so traversal reads them without an index indirection.

use glam::{UVec2, Vec3};
use obvhs::aabb::Aabb;
use obvhs::faststack::{FastStack, StackStack};
use obvhs::{BvhBuildParams, cwbvh::CwBvh, cwbvh::node::CwBvhNode, ray::Ray, ray::RayHit};

use crate::packet::FlatGeometry;
use crate::shape::{
    Primitive, RayShear, Shape, intersect_parallelogram, intersect_sphere, intersect_triangle, to_a,
};

/// The closest hit of a ray.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Hit {
    pub t: f32,
    /// Index into [`Geometry::primitives`].
    pub prim: u32,
    /// Barycentrics of p1 and p2 (triangles), (u, v) (parallelograms).
    pub b1: f32,
    pub b2: f32,
}

/// Depth of the traversal stack: obvhs' `TRAVERSAL_STACK_SIZE` is 32, but
/// its stack overwrites its top when full (dropping a subtree), and
/// degenerate input (thousands of coincident copies) builds trees deeper
/// than that; 1 KiB per thread, reused across rays, costs nothing measurable.
const STACK_SIZE: usize = 128;

/// The traversal's node stack, kept by the caller across rays: obvhs' own
/// entry points build and zero a fresh 256-byte stack for every ray, which
/// was 2.8 % of a cornell-box sample's instructions.
pub(crate) struct Scratch {
    /// For obvhs' traversal (`traverse!`).
    groups: StackStack<UVec2, STACK_SIZE>,
    /// The walks through large geometry in progress ([`Walk`]), kept here
    /// rather than set up for each packet of rays.
    walks: [Slot; WALKS],
}

/// Room for one walk: the ray's id (from [`Geometry::walk_all`]'s
/// caller), its state and its stack. The stack grows on first use: small
/// scenes never touch it.
struct Slot {
    id: u32,
    walk: Walk,
    stack: Vec<Pending>,
}

/// How many rays' walks through a large tree [`Geometry::walk_all`]
/// interleaves.
const WALKS: usize = 8;

/// Children of one node that a ray entered and has not visited yet, with
/// the distance at which it enters each: a closest-hit ray that has found a
/// hit nearer than a child's entry skips that child without reading it.
/// On large meshes each skipped node is a cache miss saved.
#[derive(Clone, Copy)]
struct Pending {
    /// obvhs' node group: the first child's index, and in the high byte the
    /// children still to visit (by octant-ordered bit), the node's
    /// internal-child mask below it.
    group: UVec2,
    /// Each child's entry distance, by child slot (as [`node_entries`] gives them).
    entry: [f32; 8],
}

/// The ray's octant as obvhs' node test expects it (its private
/// `ray_get_octant_inv4`): per byte, 4/2/1 where x/y/z are non-negative.
#[inline(always)]
fn octant_inv4(dir: glam::Vec3A) -> u32 {
    (if dir.x < 0.0 { 0 } else { 0x0404_0404 })
        | (if dir.y < 0.0 { 0 } else { 0x0202_0202 })
        | (if dir.z < 0.0 { 0 } else { 0x0101_0101 })
}

/// `dir` with −0 components made +0. obvhs' node test picks a slab's near
/// plane by `direction < 0` but inverts −0 to −1/ε (`f32::signum`), so
/// along an axis where the direction is −0 it swaps near and far and the
/// interval comes out empty: such a ray (an orthographic camera's, a shadow
/// ray between axis-aligned points) missed everything. −0 + 0 = +0 in IEEE
/// arithmetic and every other value is unchanged, so no other ray's bits move.
#[inline(always)]
fn positive_zeros(dir: Vec3) -> Vec3 {
    dir + Vec3::ZERO
}

/// State for obvhs' `traverse!` macro (the fields of its `Traversal`) with
/// the stack borrowed from a [`Scratch`]; the scalars stay locals, so the
/// optimiser keeps them in registers.
struct TraversalState<'a> {
    stack: &'a mut StackStack<UVec2, STACK_SIZE>,
    current_group: UVec2,
    primitive_group: UVec2,
    oct_inv4: u32,
    primitive_id: u32,
    hitmask: u32,
}

impl<'a> TraversalState<'a> {
    #[inline(always)]
    fn new(scratch: &'a mut Scratch, dir: glam::Vec3A) -> Self {
        scratch.groups.clear();
        TraversalState {
            stack: &mut scratch.groups,
            current_group: UVec2::new(0, 0x8000_0000),
            primitive_group: UVec2::ZERO,
            oct_inv4: octant_inv4(dir),
            primitive_id: 0,
            hitmask: 0,
        }
    }
}

/// Makes exactly repeated boxes distinct: every copy after the first has
/// its max corner moved out by a deterministic amount below 10⁻⁶ of its
/// size and distance from the origin, different for each primitive index.
///
/// obvhs' PLOC pairs a node with the *last* of equally good neighbours, so
/// where merge costs tie (primitives with the same bounds: duplicated
/// geometry) no two nodes choose each other and one pair merges per pass: a
/// quadratic build (50,000 copies of two triangles took 48 s, 100,000 took
/// 110 s) and a chain-shaped tree deeper than the traversal stack. Distinct
/// sizes break the ties; a box only grows, so hits are unchanged. Boxes
/// that are not repeated are left alone: perturbing every box changed the
/// Cornell box's tree for +13 % instructions per sample.
fn break_ties(aabbs: &mut [obvhs::aabb::Aabb]) {
    use rayon::prelude::*;
    let key = |b: &obvhs::aabb::Aabb| {
        let bits = [b.min.x, b.min.y, b.min.z, b.max.x, b.max.y, b.max.z].map(f32::to_bits);
        bits.iter().fold(0u64, |h, &x| {
            (h.rotate_left(23) ^ x as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15)
        })
    };
    let mut keys: Vec<(u64, u32)> = aabbs
        .par_iter()
        .enumerate()
        .map(|(i, b)| (key(b), i as u32))
        .collect();
    keys.par_sort_unstable();
    // Equal keys are equal boxes but for hash collisions, which are
    // perturbed harmlessly.
    for run in keys.chunk_by(|a, b| a.0 == b.0) {
        for &(_, i) in &run[1..] {
            aabbs[i as usize] = tie_broken(aabbs[i as usize], i as usize);
        }
    }
}

/// `aabb` grown as [`break_ties`] describes.
fn tie_broken(aabb: obvhs::aabb::Aabb, index: usize) -> obvhs::aabb::Aabb {
    let scale = (aabb.max - aabb.min)
        .max(aabb.min.abs())
        .max(aabb.max.abs())
        .max_element();
    // A Weyl sequence: well spread over [0, 1) for consecutive indices.
    let u = ((index as u32).wrapping_mul(0x9e37_79b9) >> 8) as f32 / (1u32 << 24) as f32;
    let grow = 1e-6 * scale * (0.5 + 0.5 * u);
    obvhs::aabb::Aabb::new(aabb.min, aabb.max + glam::Vec3A::splat(grow))
}

/// obvhs' `build_cwbvh` (`obvhs::cwbvh::builder`: PLOC, reinsertion, the
/// BVH2 collapsed into CWBVH nodes), with every node's child boxes
/// quantised again ([`requantise`]): the tree, its leaves and the order of
/// each node's children are obvhs'. Its debug builds' validation is left
/// out: it would check the boxes before they are quantised again, with an
/// absolute tolerance of 10⁻⁵ (less than the rounding of coordinates of a
/// few hundred), and a depth under its 32-entry stack, which ours is not;
/// debug builds check that each box holds its content instead
/// ([`boxes_hold_their_content`]).
///
/// The boxes must be finite and within ±[`crate::scene::MAX_COORDINATE`]
/// (`Scene::build` refuses the rest): obvhs' surface-area costs are
/// products of two extents, summed over the tree, and must stay finite; an
/// infinite one left a collapse decision unmade (an index out of bounds).
fn build_cwbvh(aabbs: &[Aabb], params: BvhBuildParams) -> CwBvh {
    // (Twice the bound: `break_ties` may grow a box a little past it.)
    debug_assert!(aabbs.iter().all(|b| {
        let reach = b.min.abs().max(b.max.abs()).max_element();
        b.min.is_finite() && b.max.is_finite() && reach <= 2.0 * crate::scene::MAX_COORDINATE
    }));
    let mut bvh2 = obvhs::ploc::PlocBuilder::with_capacity(aabbs.len()).build(
        params.ploc_search_distance,
        aabbs,
        (0..aabbs.len() as u32).collect(),
        params.sort_precision,
        params.search_depth_threshold,
    );
    obvhs::bvh2::reinsertion::ReinsertionOptimizer::default().run(
        &mut bvh2,
        params.reinsertion_batch_ratio,
        None,
    );
    let leaf_size = params.max_prims_per_leaf.clamp(1, 3);
    let mut bvh = obvhs::cwbvh::bvh2_to_cwbvh::bvh2_to_cwbvh(&bvh2, leaf_size, true, false);
    requantise(&mut bvh, aabbs);
    #[cfg(debug_assertions)]
    if let Err(e) = boxes_hold_their_content(&bvh, aabbs) {
        panic!("BVH of {} boxes: {e}", aabbs.len());
    }
    bvh
}

/// How far each child box a node stores reaches past the child's content
/// on every side, relative to the node's largest extent ([`requantise`]).
const QUANTISATION_MARGIN: f64 = 1.0 / (1u32 << 18) as f64;

/// Quantises every node's child boxes again, in f64, so that each holds
/// its child's content (the union of the primitive boxes beneath it) with
/// a margin of [`QUANTISATION_MARGIN`] times the node's largest extent.
///
/// obvhs quantises a child's bounds in f32 relative to the node's min
/// corner p, `((bound − p) / e).floor()` (`.ceil()` for the max), and the
/// subtraction rounds to nearest: a box could come out smaller than its
/// child by half an ulp of the node's extent, which is the whole child
/// where the node's extent dwarfs it. In a Cornell box (z in [−5.6, 0])
/// with one vertex moved to z = −2³⁹ (the fuzzer's `bvh-usdc-spike-3`),
/// −5.6 − p rounded to a multiple of e, and the root quantised the box of
/// the room to the plane z = 0: most rays missed its walls.
/// The node test then rebuilds each plane as `q·(e/d) + (p − o)/d` in f32,
/// off by up to about 2⁻²⁴·(8·extent + 3·|plane − o|) along the axis, and
/// obvhs inverts a direction component under 2⁻²³ as ±2²³
/// (`ray::safe_inverse`), which moves the ray it tests by up to 2⁻²³·t.
/// The margin, 2⁻¹⁸ of the node's extent, covers all three for rays from
/// within about ten times the node's extent; in f64 the quantisation is
/// exact to 2⁻⁵² of the extent. Elsewhere boxes grow by a few millionths
/// of their node's extent, which changes no hit.
fn requantise(bvh: &mut CwBvh, aabbs: &[Aabb]) {
    use rayon::prelude::*;
    let leaves = in_leaf_order(bvh, aabbs);
    let contents = node_contents(bvh, &leaves);
    let requantise = |(node, content): (&mut CwBvhNode, &Aabb)| {
        let slots: [Option<Aabb>; 8] =
            std::array::from_fn(|slot| slot_content(node, slot, &contents, &leaves));
        quantise(node, content, &slots);
    };
    // In parallel where it pays: small scenes build in microseconds.
    if bvh.nodes.len() < PARALLEL_MIN {
        bvh.nodes.iter_mut().zip(&contents).for_each(requantise);
    } else {
        bvh.nodes.par_iter_mut().zip(&contents).for_each(requantise);
    }
}

/// Fewer items than this are worked through on the calling thread.
const PARALLEL_MIN: usize = 1 << 12;

/// The primitives' boxes in the order the leaves hold them (gathered once:
/// the passes over the nodes then read them in order).
fn in_leaf_order(bvh: &CwBvh, aabbs: &[Aabb]) -> Vec<Aabb> {
    use rayon::prelude::*;
    let at = |&i: &u32| aabbs[i as usize];
    if bvh.primitive_indices.len() < PARALLEL_MIN {
        bvh.primitive_indices.iter().map(at).collect()
    } else {
        bvh.primitive_indices.par_iter().map(at).collect()
    }
}

/// What child `slot` of `node` holds: the union of its primitives' boxes
/// (`leaves` in leaf order; `contents` has those of the nodes below
/// `node`), `None` if empty.
fn slot_content(node: &CwBvhNode, slot: usize, contents: &[Aabb], leaves: &[Aabb]) -> Option<Aabb> {
    if node.is_child_empty(slot) {
        None
    } else if node.is_leaf(slot) {
        let (first, count) = node.child_primitives(slot);
        let boxes = &leaves[first as usize..(first + count) as usize];
        Some(boxes.iter().fold(Aabb::empty(), |b, c| b.union(c)))
    } else {
        Some(contents[node.child_node_index(slot) as usize])
    }
}

/// The union of the primitive boxes below each node. obvhs places a
/// node's children after it, so one pass from the back finds them all.
fn node_contents(bvh: &CwBvh, leaves: &[Aabb]) -> Vec<Aabb> {
    let mut contents = vec![Aabb::empty(); bvh.nodes.len()];
    for (i, node) in bvh.nodes.iter().enumerate().rev() {
        debug_assert!(node.imask == 0 || node.child_base_idx as usize > i);
        contents[i] = (0..8)
            .filter_map(|slot| slot_content(node, slot, &contents, leaves))
            .fold(Aabb::empty(), |b, c| b.union(&c));
    }
    contents
}

/// `node`'s frame (min corner p and grid step e per axis) and child boxes
/// from its content and its children's ([`requantise`]), in obvhs' format:
/// p an f32, e a power of two (its exponent byte), each child plane
/// p + q·e for a byte q.
fn quantise(node: &mut CwBvhNode, content: &Aabb, slots: &[Option<Aabb>; 8]) {
    let (lo, hi) = (content.min.as_dvec3(), content.max.as_dvec3());
    let margin = QUANTISATION_MARGIN * (hi - lo).max_element();
    for axis in 0..3 {
        // The largest f32 at or below the margin's reach.
        let reach = lo[axis] - margin;
        let mut p = reach as f32;
        if f64::from(p) > reach {
            p = p.next_down();
        }
        let origin = f64::from(p);
        // The least power of two e = 2^k with 255·e ≥ the span (obvhs'
        // floor on the span: 10⁻²⁰), from the exponent of span / 255.
        let span = (hi[axis] + margin - origin).max(1e-20);
        let pow2 = |k: i32| f64::from_bits(((k + 1023) as u64) << 52);
        let mut k = ((span / 255.0).to_bits() >> 52) as i32 - 1023;
        while 255.0 * pow2(k) < span {
            k += 1;
        }
        let e = pow2(k);
        node.p[axis] = p;
        node.e[axis] = (k + 127) as u8;
        let (mins, maxs) = match axis {
            0 => (&mut node.child_min_x, &mut node.child_max_x),
            1 => (&mut node.child_min_y, &mut node.child_max_y),
            _ => (&mut node.child_min_z, &mut node.child_max_z),
        };
        for (slot, child) in slots.iter().enumerate() {
            if let Some(child) = child {
                let min = (f64::from(child.min[axis]) - margin - origin) / e;
                let max = (f64::from(child.max[axis]) + margin - origin) / e;
                mins[slot] = min.floor().clamp(0.0, 255.0) as u8;
                maxs[slot] = max.ceil().clamp(0.0, 255.0) as u8;
            }
        }
    }
}

/// Whether every child box of `bvh`'s nodes, as the node test rebuilds it
/// (p + q·e, here in f64), holds its child's content. Checked in builds
/// with debug assertions (tests, the fuzzer) and by the tests.
#[cfg_attr(not(debug_assertions), allow(dead_code))]
fn boxes_hold_their_content(bvh: &CwBvh, aabbs: &[Aabb]) -> Result<(), String> {
    let leaves = in_leaf_order(bvh, aabbs);
    let contents = node_contents(bvh, &leaves);
    for (i, node) in bvh.nodes.iter().enumerate() {
        let (p, e) = (node.p.as_dvec3(), node.compute_extent().as_dvec3());
        for slot in 0..8 {
            let Some(content) = slot_content(node, slot, &contents, &leaves) else {
                continue;
            };
            let quantised = node.local_child_aabb(slot);
            let min = p + quantised.min.as_dvec3() * e;
            let max = p + quantised.max.as_dvec3() * e;
            if !(min.cmple(content.min.as_dvec3()).all() && max.cmpge(content.max.as_dvec3()).all())
            {
                return Err(format!(
                    "node {i}'s child {slot} is quantised to {min}..{max}, \
                     but holds {}..{}",
                    content.min, content.max
                ));
            }
        }
    }
    Ok(())
}

/// Asks the memory system for what a node test found hit — the child
/// nodes, which are pushed on the stack and popped later, and the
/// primitives of the hit leaves, which are tested one after another — so
/// that their cache misses overlap instead of following each other: on
/// large meshes traversal waits on memory. A hint only (x86-64's
/// `prefetcht0`; nothing elsewhere): no result depends on it.
#[inline(always)]
fn prefetch_hits(bvh: &CwBvh, primitives: &[Primitive], node: &CwBvhNode, hitmask: u32) {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::x86_64::{_MM_HINT_T0, _mm_prefetch};
        if hitmask & 0xff00_0000 != 0 {
            let first = node.child_base_idx as usize;
            let count = node.imask.count_ones() as usize;
            if let Some(nodes) = bvh.nodes.get(first..first + count) {
                let start = nodes.as_ptr().cast::<i8>();
                let bytes = std::mem::size_of_val(nodes);
                let mut offset = 0;
                while offset < bytes {
                    // SAFETY: a prefetch is only a hint, and the address lies inside `nodes`.
                    unsafe { _mm_prefetch::<_MM_HINT_T0>(start.add(offset)) };
                    offset += 64;
                }
            }
        }
        let mut leaves = hitmask & 0x00ff_ffff;
        while leaves != 0 {
            let index = node.primitive_base_idx as usize + leaves.trailing_zeros() as usize;
            if let Some(prim) = primitives.get(index) {
                // SAFETY: as above.
                unsafe { _mm_prefetch::<_MM_HINT_T0>((prim as *const Primitive).cast()) };
            }
            leaves &= leaves - 1;
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = (bvh, primitives, node, hitmask);
}

/// Which children of `node` the ray enters, and the distance at which it
/// enters each (by child slot; meaningful for the entered ones): the
/// largest of the three slabs' near distances and obvhs' epsilon; a child
/// is entered where that is at most the ray's `tmax`. On x86-64 this is
/// obvhs' CWBVH node test (`CwBvhNode::intersect_ray_simd`), the same
/// arithmetic per child, with the hit mask assembled in SIMD instead of by
/// a branch per child and a scalar extraction of its bits: on incoherent
/// rays those eight branches mispredict. Equal masks are tested against
/// obvhs' own test (`simd_node_test_hits_what_obvhs_hits`).
#[inline(always)]
fn node_entries(node: &CwBvhNode, ray: &Ray, oct_inv4: u32) -> (u32, [f32; 8]) {
    #[cfg(target_arch = "x86_64")]
    // SAFETY: SSE2 is part of x86-64; `get_unchecked` reads bytes 0..8 of 8-byte arrays.
    unsafe {
        use std::arch::x86_64::*;
        let dir_inv = node.compute_extent() * ray.inv_direction;
        let org = (glam::Vec3A::from(node.p) - ray.origin) * ray.inv_direction;
        let (dix, diy, diz) = (
            _mm_set1_ps(dir_inv.x),
            _mm_set1_ps(dir_inv.y),
            _mm_set1_ps(dir_inv.z),
        );
        let (ox, oy, oz) = (_mm_set1_ps(org.x), _mm_set1_ps(org.y), _mm_set1_ps(org.z));
        let (rdx, rdy, rdz) = (
            ray.direction.x < 0.0,
            ray.direction.y < 0.0,
            ray.direction.z < 0.0,
        );
        let (child_bits8, bit_index8) = node.get_child_and_index_bits(oct_inv4);
        let q = |v: &[u8; 8], i: usize| {
            _mm_set_ps(
                *v.get_unchecked(i * 4 + 3) as f32,
                *v.get_unchecked(i * 4 + 2) as f32,
                *v.get_unchecked(i * 4 + 1) as f32,
                *v.get_unchecked(i * 4) as f32,
            )
        };
        // Slabs of four children at a time, near plane first along each
        // axis by the direction's sign; mul then add (no FMA), as obvhs.
        let slab = |lo: __m128, hi: __m128, neg: bool, inv: __m128, o: __m128| {
            let (near, far) = if neg { (hi, lo) } else { (lo, hi) };
            (
                _mm_add_ps(_mm_mul_ps(near, inv), o),
                _mm_add_ps(_mm_mul_ps(far, inv), o),
            )
        };
        let axes = [
            (&node.child_min_x, &node.child_max_x, rdx, dix, ox),
            (&node.child_min_y, &node.child_max_y, rdy, diy, oy),
            (&node.child_min_z, &node.child_max_z, rdz, diz, oz),
        ];
        let mut entered = [_mm_setzero_si128(); 2];
        let mut entry = [0.0f32; 8];
        for (i, entered) in entered.iter_mut().enumerate() {
            let [(tmin_x, tmax_x), (tmin_y, tmax_y), (tmin_z, tmax_z)] =
                axes.map(|(lo, hi, neg, inv, o)| slab(q(lo, i), q(hi, i), neg, inv, o));
            let tmin = _mm_max_ps(tmin_x, _mm_max_ps(tmin_y, tmin_z));
            let tmax = _mm_min_ps(tmax_x, _mm_min_ps(tmax_y, tmax_z));
            let tmin = _mm_max_ps(tmin, _mm_set1_ps(NODE_EPSILON));
            let tmax = _mm_min_ps(tmax, _mm_set1_ps(ray.tmax));
            _mm_storeu_ps(entry.as_mut_ptr().add(4 * i), tmin);
            *entered = _mm_castps_si128(_mm_cmple_ps(tmin, tmax));
        }
        // Each entered child's bits shifted to their place (obvhs'
        // `child_bits << bit_index`), in SSE2 so the baseline build can run
        // it too: the shift by k is a multiplication by 2^k in f32, exact
        // since child bits are at most 3 bits wide, and 1·2^31 converts to
        // the integer-indefinite 0x8000_0000, which is that very bit.
        let zero = _mm_setzero_si128();
        let widen = |bytes: u64| {
            let v = _mm_unpacklo_epi8(_mm_cvtsi64_si128(bytes as i64), zero);
            (_mm_unpacklo_epi16(v, zero), _mm_unpackhi_epi16(v, zero))
        };
        let shifted = |bits: __m128i, index: __m128i| {
            let pow2 = _mm_add_epi32(_mm_slli_epi32::<23>(index), _mm_set1_epi32(127 << 23));
            _mm_cvttps_epi32(_mm_mul_ps(_mm_cvtepi32_ps(bits), _mm_castsi128_ps(pow2)))
        };
        let (bits_lo, bits_hi) = widen(child_bits8);
        let (index_lo, index_hi) = widen(bit_index8);
        let lo = _mm_and_si128(shifted(bits_lo, index_lo), entered[0]);
        let hi = _mm_and_si128(shifted(bits_hi, index_hi), entered[1]);
        let or = _mm_or_si128(lo, hi);
        let or = _mm_or_si128(or, _mm_shuffle_epi32::<0b01_00_11_10>(or));
        let or = _mm_or_si128(or, _mm_shuffle_epi32::<0b10_11_00_01>(or));
        (_mm_cvtsi128_si32(or) as u32, entry)
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        // obvhs' portable test (`intersect_ray_basic`) per child, whose
        // operations the SSE2 code above does four children at a time.
        let dir_inv = node.compute_extent() * ray.inv_direction;
        let org = (glam::Vec3A::from(node.p) - ray.origin) * ray.inv_direction;
        let neg = ray.direction.cmplt(glam::Vec3A::ZERO);
        let entry = std::array::from_fn(|child| {
            let lo = glam::Vec3A::new(
                node.child_min_x[child] as f32,
                node.child_min_y[child] as f32,
                node.child_min_z[child] as f32,
            );
            let hi = glam::Vec3A::new(
                node.child_max_x[child] as f32,
                node.child_max_y[child] as f32,
                node.child_max_z[child] as f32,
            );
            let near = glam::Vec3A::select(neg, hi, lo);
            (near * dir_inv + org).max_element().max(NODE_EPSILON)
        });
        (node.intersect_ray(ray, oct_inv4), entry)
    }
}

/// A CWBVH node test for [`Walk`]s: which children a ray enters and at
/// what distance ([`node_entries`]'s contract). Zero-sized: which one runs
/// is chosen where a walk starts, once per query, by the copy of the query
/// compiled for the CPU.
pub(crate) trait NodeTest: Copy {
    fn entries(self, node: &CwBvhNode, ray: &Ray, oct_inv4: u32) -> (u32, [f32; 8]);
}

/// [`node_entries`]: four children per SSE instruction.
#[derive(Clone, Copy)]
pub(crate) struct SseNodes;

impl NodeTest for SseNodes {
    #[inline(always)]
    fn entries(self, node: &CwBvhNode, ray: &Ray, oct_inv4: u32) -> (u32, [f32; 8]) {
        node_entries(node, ray, oct_inv4)
    }
}

/// All eight children per AVX2 instruction ([`node_entries_avx2`]); only
/// made where the CPU has AVX2, and only worth it inside a copy of the
/// query compiled for it, where the intrinsics inline.
#[cfg(target_arch = "x86_64")]
#[derive(Clone, Copy)]
pub(crate) struct Avx2Nodes(());

#[cfg(target_arch = "x86_64")]
impl Avx2Nodes {
    pub(crate) fn detect() -> Option<Avx2Nodes> {
        (is_x86_feature_detected!("avx") && is_x86_feature_detected!("avx2"))
            .then_some(Avx2Nodes(()))
    }
}

/// The packets' proof of AVX2 is proof enough for the node test.
#[cfg(target_arch = "x86_64")]
impl From<crate::packet::Avx2> for Avx2Nodes {
    fn from(_: crate::packet::Avx2) -> Avx2Nodes {
        Avx2Nodes(())
    }
}

#[cfg(target_arch = "x86_64")]
impl NodeTest for Avx2Nodes {
    #[inline(always)]
    fn entries(self, node: &CwBvhNode, ray: &Ray, oct_inv4: u32) -> (u32, [f32; 8]) {
        // SAFETY: an `Avx2Nodes` exists only where the CPU has AVX2.
        unsafe { node_entries_avx2(node, ray, oct_inv4) }
    }
}

/// [`node_entries`] with all eight children in one AVX register: per
/// child the same IEEE operations in the same order (mul then add, no
/// FMA; `max`/`min` with the same operands first), so the same entries
/// and masks; the children's bits are shifted into place by `vpsllvd`,
/// obvhs' own `child_bits << bit_index`. Helpers are functions, not
/// closures: a closure LLVM keeps out of line loses the caller's target
/// features, and with them the intrinsics' inlining (a one-ray query ran
/// 2.5× slower so).
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn node_entries_avx2(node: &CwBvhNode, ray: &Ray, oct_inv4: u32) -> (u32, [f32; 8]) {
    use std::arch::x86_64::*;
    /// Eight quantised plane offsets as f32.
    #[inline(always)]
    unsafe fn planes(v: &[u8; 8]) -> __m256 {
        // SAFETY: the caller has AVX2; the load reads the 8-byte array.
        unsafe { _mm256_cvtepi32_ps(_mm256_cvtepu8_epi32(_mm_loadl_epi64(v.as_ptr().cast()))) }
    }
    /// One axis' near and far distances for all eight children.
    #[inline(always)]
    unsafe fn slab(lo: &[u8; 8], hi: &[u8; 8], neg: bool, inv: f32, o: f32) -> (__m256, __m256) {
        let (near, far) = if neg { (hi, lo) } else { (lo, hi) };
        // SAFETY: the caller has AVX2.
        unsafe {
            let (inv, o) = (_mm256_set1_ps(inv), _mm256_set1_ps(o));
            (
                _mm256_add_ps(_mm256_mul_ps(planes(near), inv), o),
                _mm256_add_ps(_mm256_mul_ps(planes(far), inv), o),
            )
        }
    }
    /// Eight bytes widened to eight u32 lanes.
    #[inline(always)]
    unsafe fn widen(bytes: u64) -> __m256i {
        // SAFETY: the caller has AVX2.
        unsafe { _mm256_cvtepu8_epi32(_mm_cvtsi64_si128(bytes as i64)) }
    }
    // SAFETY (all below): the caller has AVX2.
    unsafe {
        let dir_inv = node.compute_extent() * ray.inv_direction;
        let org = (glam::Vec3A::from(node.p) - ray.origin) * ray.inv_direction;
        let d = ray.direction;
        let (tmin_x, tmax_x) = slab(
            &node.child_min_x,
            &node.child_max_x,
            d.x < 0.0,
            dir_inv.x,
            org.x,
        );
        let (tmin_y, tmax_y) = slab(
            &node.child_min_y,
            &node.child_max_y,
            d.y < 0.0,
            dir_inv.y,
            org.y,
        );
        let (tmin_z, tmax_z) = slab(
            &node.child_min_z,
            &node.child_max_z,
            d.z < 0.0,
            dir_inv.z,
            org.z,
        );
        let tmin = _mm256_max_ps(tmin_x, _mm256_max_ps(tmin_y, tmin_z));
        let tmax = _mm256_min_ps(tmax_x, _mm256_min_ps(tmax_y, tmax_z));
        let tmin = _mm256_max_ps(tmin, _mm256_set1_ps(NODE_EPSILON));
        let tmax = _mm256_min_ps(tmax, _mm256_set1_ps(ray.tmax));
        let mut entry = [0.0f32; 8];
        _mm256_storeu_ps(entry.as_mut_ptr(), tmin);
        // `cmpleps` as in the SSE test: ordered, false for NaN.
        let entered = _mm256_castps_si256(_mm256_cmp_ps::<_CMP_LE_OS>(tmin, tmax));
        let (child_bits8, bit_index8) = node.get_child_and_index_bits(oct_inv4);
        let bits = _mm256_and_si256(
            _mm256_sllv_epi32(widen(child_bits8), widen(bit_index8)),
            entered,
        );
        let or = _mm_or_si128(
            _mm256_castsi256_si128(bits),
            _mm256_extracti128_si256::<1>(bits),
        );
        let or = _mm_or_si128(or, _mm_shuffle_epi32::<0b01_00_11_10>(or));
        let or = _mm_or_si128(or, _mm_shuffle_epi32::<0b10_11_00_01>(or));
        (_mm_cvtsi128_si32(or) as u32, entry)
    }
}

/// obvhs' node test's lower bound on a child's entry distance (its private `EPSILON`).
const NODE_EPSILON: f32 = 0.0001;

/// Up to this many primitives, the BVH is built with obvhs' slow preset.
const THOROUGH_BUILD_MAX_PRIMS: usize = 65_536;

pub(crate) struct Geometry {
    bvh: Option<CwBvh>,
    /// In BVH order.
    primitives: Vec<Primitive>,
    /// Whether the tree and its primitives outgrow the caches
    /// ([`LARGE_GEOMETRY_BYTES`]). Traversal then walks ([`Walk`]): our
    /// node test, prefetching what it hits, and both arrays sit in huge pages; on the
    /// Cornell box, whose tree sits in L1, the prefetches were 4.5 % more
    /// instructions for nothing and obvhs' node test is faster.
    large: bool,
    /// Scenes of a few primitives: all of them by kind, for ray packets.
    flat: Option<FlatGeometry>,
}

/// Trees and primitives of more bytes than this are traversed by [`Walk`]s,
/// with our node test ([`node_entries`]) and prefetching ([`prefetch_hits`]),
/// and kept in huge pages ([`collect_in_huge_pages`]). Measured on height
/// fields (2-core Xeon VM, 2 MiB of L2 per core): at 1M triangles (~70 MB)
/// prefetching gained 7–22 % on incoherent closest-hit and 13–23 % on
/// incoherent shadow rays, huge pages another 9–14 % (5M: 13–15 %). At 100k
/// (~7 MB) prefetching alone gained nothing, but the walks did (2026-12-16,
/// three alternations of the throughput bench, M rays/s, one thread,
/// incoherent closest hit 2.77–3.07 vs 2.59–2.90, shadow 3.50–3.68 vs
/// 2.79–3.06; a render of two facing 50k-triangle fields 0.242 vs 0.214 M
/// samples/s, medians of five), hence 4 MiB, about 60k triangles.
const LARGE_GEOMETRY_BYTES: usize = 4 << 20;

/// `items` collected into a vector whose memory the kernel is asked to
/// back with 2 MiB pages (Linux's transparent huge pages, `madvise` mode,
/// before the first write so that the pages are faulted in huge). An
/// incoherent ray through a 1M-triangle tree touches a handful of nodes
/// and primitives scattered over ~70 MB: with 4 KiB pages nearly each is
/// also a TLB miss, which under virtualisation is a two-level page walk.
/// A hint: where it is refused (another OS, THP off) nothing changes.
fn collect_in_huge_pages<T: Send>(
    items: impl rayon::iter::IndexedParallelIterator<Item = T>,
) -> Vec<T> {
    use rayon::iter::ParallelExtend;
    let mut out = Vec::with_capacity(items.len());
    #[cfg(target_os = "linux")]
    {
        const PAGE: usize = 4096;
        let start = out.as_ptr() as usize;
        let end = start + out.capacity() * std::mem::size_of::<T>();
        // Only whole pages inside the allocation are advised.
        let (first, last) = (start.next_multiple_of(PAGE), end / PAGE * PAGE);
        if last > first {
            // SAFETY: the range lies inside `out`'s allocation, and the
            // advice changes how pages are backed, never their contents.
            unsafe {
                libc::madvise(
                    first as *mut libc::c_void,
                    last - first,
                    libc::MADV_HUGEPAGE,
                )
            };
        }
    }
    // Filled in parallel: the first-touch faults, each zeroing 2 MiB, are
    // most of the cost.
    out.par_extend(items);
    out
}

/// One ray's walk through a large tree, a node at a time: obvhs' traversal
/// order and node test (`traverse!`, [`node_entries`]), with two changes.
///
/// - A child that a node test found entered is skipped, unread, if the ray
///   has since found a hit nearer than the child's entry distance (as
///   Embree's traversal does). obvhs' instead fetches and tests such
///   children against the shortened ray. A skipped child holds no nearer
///   hit: any hit inside its box lies beyond the entry distance.
/// - It stops after each node test, having prefetched what the test found,
///   so that other rays' walks can run while those loads are on their way
///   ([`Geometry::walk_all`]). Alone, a ray walks on at once.
///
/// A ray's hit does not depend on which other rays walk beside it, or
/// whether any do: each walk is the same operations in the same order.
struct Walk {
    org: Vec3,
    /// Unit length, −0 made +0 ([`positive_zeros`]).
    dir: Vec3,
    /// obvhs' form of the ray; its `tmax` shrinks to each nearer hit.
    ray: Ray,
    /// The ray's extent when it started: what counts as a hit.
    tmax: f32,
    /// See [`intersect_primitive`].
    shear: Option<RayShear>,
    oct_inv4: u32,
    /// The node group being visited.
    current: Pending,
    /// Primitives of the last node's entered leaves, still to test.
    primitives: UVec2,
    /// The nearest hit so far.
    hit: RayHit,
    bary: (f32, f32),
}

/// The root, as obvhs starts: child bit 31 of a group based at node 0,
/// entered at any distance.
const ROOT: Pending = Pending {
    group: UVec2::new(0, 0x8000_0000),
    entry: [f32::NEG_INFINITY; 8],
};

impl Walk {
    /// A walk along `org + t·dir`, t in (0, tmax), `dir` unit length, that
    /// will push onto `stack` (emptied here).
    #[inline(always)]
    fn new(org: Vec3, dir: Vec3, tmax: f32, stack: &mut Vec<Pending>) -> Walk {
        stack.clear();
        let dir = positive_zeros(dir);
        let ray = Ray::new(to_a(org), to_a(dir), 0.0, tmax);
        Walk {
            org,
            dir,
            oct_inv4: octant_inv4(ray.direction),
            ray,
            tmax,
            shear: None,
            current: ROOT,
            primitives: UVec2::ZERO,
            hit: RayHit::none(),
            bary: (0.0, 0.0),
        }
    }

    /// Tests the primitives the last node test found, then the next node
    /// the ray enters, and prefetches what that test found. With `ANY` (a
    /// shadow ray) the walk ends at the first hit, which is all it needs.
    /// False once the walk is over.
    #[inline(always)]
    fn step<const ANY: bool, N: NodeTest>(
        &mut self,
        geometry: &Geometry,
        bvh: &CwBvh,
        stack: &mut Vec<Pending>,
        test: N,
    ) -> bool {
        while self.primitives.y != 0 {
            let local = obvhs::cwbvh::firstbithigh(self.primitives.y);
            self.primitives.y &= !(1u32 << local);
            let id = self.primitives.x + local;
            let prim = &geometry.primitives[id as usize];
            if let Some((t, b1, b2)) = intersect_primitive(
                prim,
                self.org,
                self.dir,
                &mut self.shear,
                self.ray.tmin,
                self.ray.tmax,
            ) {
                // A reported hit is nearer than the current one.
                self.hit.primitive_id = id;
                self.hit.t = t;
                self.bary = (b1, b2);
                self.ray.tmax = t;
                if ANY {
                    return false;
                }
            }
        }
        // The next child to visit, from the current group or the stack.
        loop {
            if self.current.group.y & 0xff00_0000 == 0 {
                match stack.pop() {
                    Some(pending) => self.current = pending,
                    None => return false,
                }
                continue;
            }
            let hits_imask = self.current.group.y;
            let offset = obvhs::cwbvh::firstbithigh(hits_imask);
            self.current.group.y &= !(1u32 << offset);
            let slot = (offset - 24) ^ (self.oct_inv4 & 0xff);
            // A shadow ray's extent never shrinks: nothing to skip.
            if !ANY && self.current.entry[slot as usize] > self.ray.tmax {
                continue;
            }
            if self.current.group.y & 0xff00_0000 != 0 {
                stack.push(self.current);
            }
            let rank = (hits_imask & !(0xffff_ffffu32 << slot)).count_ones();
            let node = &bvh.nodes[(self.current.group.x + rank) as usize];
            let (mask, entry) = test.entries(node, &self.ray, self.oct_inv4);
            prefetch_hits(bvh, &geometry.primitives, node, mask);
            self.current = Pending {
                group: UVec2::new(
                    node.child_base_idx,
                    (mask & 0xff00_0000) | node.imask as u32,
                ),
                entry,
            };
            self.primitives = UVec2::new(node.primitive_base_idx, mask & 0x00ff_ffff);
            return true;
        }
    }

    /// The nearest hit found (with `ANY`: a hit, if any).
    #[inline(always)]
    fn hit(&self) -> Option<Hit> {
        (self.hit.t < self.tmax).then_some(Hit {
            t: self.hit.t,
            prim: self.hit.primitive_id,
            b1: self.bary.0,
            b2: self.bary.1,
        })
    }
}

impl Geometry {
    pub(crate) fn build(primitives: Vec<Primitive>) -> Geometry {
        if primitives.is_empty() {
            return Geometry {
                bvh: None,
                primitives,
                large: false,
                flat: None,
            };
        }
        let mut aabbs: Vec<_> = primitives.iter().map(Primitive::aabb).collect();
        break_ties(&mut aabbs);
        // Small scenes build in milliseconds whatever the preset, so they
        // get obvhs' thorough one (wider PLOC search, more reinsertion):
        // −5.8 % instructions per cornell-box sample under callgrind. Large
        // ones keep the preset that builds about as fast as Embree.
        let params = if aabbs.len() <= THOROUGH_BUILD_MAX_PRIMS {
            BvhBuildParams::slow_build()
        } else {
            BvhBuildParams::medium_build()
        };
        let bvh = build_cwbvh(&aabbs, params);
        Geometry::with_tree(primitives, bvh)
    }

    /// The geometry of `primitives` over `bvh`, a tree of their boxes in
    /// their order.
    fn with_tree(primitives: Vec<Primitive>, mut bvh: CwBvh) -> Geometry {
        let large = std::mem::size_of_val(bvh.nodes.as_slice())
            + std::mem::size_of_val(primitives.as_slice())
            > LARGE_GEOMETRY_BYTES;
        let at = |&i: &u32| primitives[i as usize];
        let ordered: Vec<Primitive> = if large {
            use rayon::prelude::*;
            bvh.nodes = collect_in_huge_pages(bvh.nodes.par_iter().copied());
            collect_in_huge_pages(bvh.primitive_indices.par_iter().map(at))
        } else {
            bvh.primitive_indices.iter().map(at).collect()
        };
        // Leaves now index `ordered` directly.
        bvh.primitive_indices = (0..ordered.len() as u32).collect();
        Geometry {
            large,
            flat: FlatGeometry::new(&ordered),
            bvh: Some(bvh),
            primitives: ordered,
        }
    }

    /// Levels of nodes from the root to the deepest leaf.
    pub(crate) fn depth(&self) -> usize {
        let Some(bvh) = &self.bvh else { return 0 };
        let mut deepest = 0;
        let mut pending = vec![(0usize, 1usize)];
        while let Some((index, depth)) = pending.pop() {
            deepest = deepest.max(depth);
            let node = &bvh.nodes[index];
            for slot in 0..8 {
                if node.imask & (1 << slot) != 0 {
                    let rank = (node.imask & ((1u8 << slot) - 1)).count_ones() as usize;
                    pending.push((node.child_base_idx as usize + rank, depth + 1));
                }
            }
        }
        deepest
    }

    /// Traverses as if the tree outgrew the caches ([`Walk`]s), whatever
    /// its size: lets tests run those walks on small scenes.
    #[cfg(all(test, target_arch = "x86_64"))]
    pub(crate) fn walk_as_large(&mut self) {
        self.large = true;
    }

    /// The deepest tree the traversal stack serves: each level pushes at
    /// most one group, and obvhs' fixed stack overwrites its top when full.
    pub(crate) const MAX_DEPTH: usize = STACK_SIZE - 2;

    pub(crate) fn primitives(&self) -> &[Primitive] {
        &self.primitives
    }

    /// The flat list of a small scene's primitives, for ray packets.
    #[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
    pub(crate) fn flat(&self) -> Option<&FlatGeometry> {
        self.flat.as_ref()
    }

    /// Traversal state to reuse across the rays one thread traces.
    pub(crate) fn scratch(&self) -> Scratch {
        Scratch {
            groups: StackStack::default(),
            walks: std::array::from_fn(|_| Slot {
                id: 0,
                walk: Walk::new(Vec3::ZERO, Vec3::X, 0.0, &mut Vec::new()),
                stack: Vec::new(),
            }),
        }
    }

    /// Closest hit along `org + t·dir`, t in (0, tmax). `dir` is unit length.
    #[cfg(test)]
    #[inline(always)]
    pub(crate) fn intersect(
        &self,
        org: Vec3,
        dir: Vec3,
        tmax: f32,
        scratch: &mut Scratch,
    ) -> Option<Hit> {
        self.intersect_with(SseNodes, org, dir, tmax, scratch)
    }

    /// Closest hit along `org + t·dir`, t in (0, tmax); `dir` is unit
    /// length. Large trees are walked with node test `test` (each compiled
    /// copy of a hot loop passes its own; the answer does not depend on it).
    #[inline(always)]
    pub(crate) fn intersect_with(
        &self,
        test: impl NodeTest,
        org: Vec3,
        dir: Vec3,
        tmax: f32,
        scratch: &mut Scratch,
    ) -> Option<Hit> {
        if self.large {
            self.walk_alone::<false, _>(test, org, dir, tmax, scratch)
        } else if self.flat.is_some() {
            self.closest_hit::<true>(org, dir, tmax, scratch)
        } else {
            self.closest_hit::<false>(org, dir, tmax, scratch)
        }
    }

    /// Whether anything blocks `org + t·dir` for t in (0, tmax).
    #[cfg(test)]
    #[inline(always)]
    pub(crate) fn occluded(&self, org: Vec3, dir: Vec3, tmax: f32, scratch: &mut Scratch) -> bool {
        self.occluded_with(SseNodes, org, dir, tmax, scratch)
    }

    /// Whether anything blocks `org + t·dir` for t in (0, tmax), with node
    /// test `test` as in [`intersect_with`](Self::intersect_with).
    #[inline(always)]
    pub(crate) fn occluded_with(
        &self,
        test: impl NodeTest,
        org: Vec3,
        dir: Vec3,
        tmax: f32,
        scratch: &mut Scratch,
    ) -> bool {
        if self.large {
            self.walk_alone::<true, _>(test, org, dir, tmax, scratch)
                .is_some()
        } else {
            self.any_hit(org, dir, tmax, scratch)
        }
    }

    /// One ray's walk from start to end, in the first walk slot: a large
    /// tree's traversal of one ray ([`Walk`]; with `ANY`, a shadow ray's).
    #[inline(always)]
    fn walk_alone<const ANY: bool, N: NodeTest>(
        &self,
        test: N,
        org: Vec3,
        dir: Vec3,
        tmax: f32,
        scratch: &mut Scratch,
    ) -> Option<Hit> {
        let bvh = self.bvh.as_ref()?;
        let stack = &mut scratch.walks[0].stack;
        let mut walk = Walk::new(org, dir, tmax, stack);
        while walk.step::<ANY, _>(self, bvh, stack, test) {}
        walk.hit()
    }

    /// Traces many rays, up to [`WALKS`] of them at a time: a step of each
    /// walk in turn ([`Walk::step`]), so that while one ray's nodes and
    /// primitives are on their way from memory the others compute.
    /// `next` gives the rays (an id, origin, unit direction and extent;
    /// none left: `None`), `done` gets each ray's id and closest hit in the
    /// order they end; with `ANY` (shadow rays) only whether there is a hit
    /// counts, and which one it is is unspecified (on geometry within the
    /// caches, where [`occluded_with`](Self::occluded_with) reports none, a
    /// placeholder). Each ray's answer is what [`intersect_with`](Self::intersect_with)
    /// (or `occluded`) gives it. Interleaved on large geometry only, where
    /// traversal waits on memory; elsewhere it traces one ray at a time.
    #[inline(always)]
    pub(crate) fn walk_all<const ANY: bool, N: NodeTest>(
        &self,
        test: N,
        scratch: &mut Scratch,
        mut next: impl FnMut() -> Option<(u32, Vec3, Vec3, f32)>,
        mut done: impl FnMut(u32, Option<Hit>),
    ) {
        let bvh = match &self.bvh {
            Some(bvh) if self.large => bvh,
            _ => {
                while let Some((id, org, dir, tmax)) = next() {
                    let hit = if ANY {
                        // The placeholder: whether, not which.
                        self.occluded_with(test, org, dir, tmax, scratch)
                            .then_some(Hit {
                                t: 0.0,
                                prim: 0,
                                b1: 0.0,
                                b2: 0.0,
                            })
                    } else {
                        self.intersect_with(test, org, dir, tmax, scratch)
                    };
                    done(id, hit);
                }
                return;
            }
        };
        let mut active = 0u32;
        let mut more = true;
        while more || active != 0 {
            for (l, Slot { id, walk, stack }) in scratch.walks.iter_mut().enumerate() {
                if active & (1 << l) == 0 {
                    let Some((ray, org, dir, tmax)) = more.then(&mut next).flatten() else {
                        more = false;
                        continue;
                    };
                    (*id, *walk) = (ray, Walk::new(org, dir, tmax, stack));
                    // The root's test at once, before the walk's turn
                    // below: the root is always in cache, so stopping after
                    // it hides no load, and the rays that enter none of its
                    // children end here. Callgrind: −9 % instructions per
                    // batched query on the 100k field, closest hit and shadow.
                    if !walk.step::<ANY, _>(self, bvh, stack, test) {
                        done(*id, walk.hit());
                        continue;
                    }
                    active |= 1 << l;
                }
                if !walk.step::<ANY, _>(self, bvh, stack, test) {
                    done(*id, walk.hit());
                    active &= !(1 << l);
                }
            }
        }
    }

    /// Trees within the caches use obvhs' own node test
    /// (`CwBvhNode::intersect_ray`): where a tree sits in L1, as the
    /// Cornell box's does, and rays branch alike, its branches predict well
    /// (the kernel bench's Cornell-box rays took 90–94 ns with it against
    /// 103–107 ns with ours, [`node_entries`]). Same masks.
    ///
    /// With `FLAT_ORDER` (scenes that also have a flat list), of equally
    /// near hits the one first in the flat list's order wins
    /// ([`FlatGeometry`]), so that a packet on an AVX2 CPU and this
    /// traversal on any other CPU return the same hit; otherwise the first
    /// found.
    #[inline(always)]
    fn closest_hit<const FLAT_ORDER: bool>(
        &self,
        org: Vec3,
        dir: Vec3,
        tmax: f32,
        scratch: &mut Scratch,
    ) -> Option<Hit> {
        let bvh = self.bvh.as_ref()?;
        let dir = positive_zeros(dir);
        // See `intersect_primitive`.
        let mut shear: Option<RayShear> = None;
        let mut ray = Ray::new(to_a(org), to_a(dir), 0.0, tmax);
        let mut hit = RayHit::none();
        let mut bary = (0.0f32, 0.0f32);
        let mut state = TraversalState::new(scratch, ray.direction);
        let mut node;
        obvhs::traverse!(
            bvh,
            node,
            state,
            node.intersect_ray(&ray, state.oct_inv4),
            {
                let id = state.primitive_id;
                let prim = &self.primitives[id as usize];
                if let Some((t, b1, b2)) =
                    intersect_primitive(prim, org, dir, &mut shear, ray.tmin, ray.tmax)
                {
                    // Without FLAT_ORDER a reported hit is always nearer
                    // than the current one (tmax shrinks to it).
                    let nearer = !FLAT_ORDER
                        || t < hit.t
                        || flat_order(prim, id)
                            < flat_order(
                                &self.primitives[hit.primitive_id as usize],
                                hit.primitive_id,
                            );
                    if nearer {
                        hit.primitive_id = id;
                        hit.t = t;
                        bary = (b1, b2);
                        // With FLAT_ORDER, equally near hits are still tested.
                        ray.tmax = if FLAT_ORDER { t.next_up() } else { t };
                    }
                }
            }
        );
        (hit.t < tmax).then_some(Hit {
            t: hit.t,
            prim: hit.primitive_id,
            b1: bary.0,
            b2: bary.1,
        })
    }

    #[inline(always)]
    fn any_hit(&self, org: Vec3, dir: Vec3, tmax: f32, scratch: &mut Scratch) -> bool {
        let Some(bvh) = self.bvh.as_ref() else {
            return false;
        };
        let dir = positive_zeros(dir);
        // See `intersect_primitive`.
        let mut shear: Option<RayShear> = None;
        let ray = Ray::new(to_a(org), to_a(dir), 0.0, tmax);
        let mut state = TraversalState::new(scratch, ray.direction);
        let mut node;
        let mut blocked = false;
        'traversal: {
            obvhs::traverse!(
                bvh,
                node,
                state,
                node.intersect_ray(&ray, state.oct_inv4),
                {
                    let prim = &self.primitives[state.primitive_id as usize];
                    let t = intersect_primitive(prim, org, dir, &mut shear, ray.tmin, ray.tmax)
                        .map_or(f32::INFINITY, |h| h.0);
                    if t < ray.tmax {
                        blocked = true;
                        break 'traversal;
                    }
                }
            );
        }
        blocked
    }
}

/// One primitive's hit in (tmin, tmax): t and its two surface parameters
/// (barycentrics of p1 and p2 for triangles, (u, v) for parallelograms, 0
/// for spheres). `shear` is the triangle test's per-ray set-up, made on the
/// first triangle a ray meets: many rays (walls and boxes of
/// parallelograms) meet none.
#[inline(always)]
fn intersect_primitive(
    prim: &Primitive,
    org: Vec3,
    dir: Vec3,
    shear: &mut Option<RayShear>,
    tmin: f32,
    tmax: f32,
) -> Option<(f32, f32, f32)> {
    match &prim.shape {
        Shape::Triangle(t) => intersect_triangle(
            t,
            shear.get_or_insert_with(|| RayShear::new(org, dir)),
            tmin,
            tmax,
        ),
        Shape::Parallelogram(q) => intersect_parallelogram(q, org, dir, tmin, tmax),
        Shape::Sphere(s) => intersect_sphere(s, org, dir, tmin, tmax).map(|t| (t, 0.0, 0.0)),
    }
}

/// A primitive's place in a flat list's order ([`FlatGeometry`]):
/// parallelograms, then triangles, then spheres, each by index.
#[inline(always)]
fn flat_order(prim: &Primitive, index: u32) -> u32 {
    let kind = match prim.shape {
        Shape::Parallelogram(_) => 0,
        Shape::Triangle(_) => 1,
        Shape::Sphere(_) => 2,
    };
    kind << 30 | index
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::shape::{NO_ATTRIBUTES, NO_LIGHT, Triangle};

    /// A soup of small random triangles in the unit cube, and a generator
    /// of uniform numbers (a fixed LCG: the test is reproducible).
    fn soup(count: usize) -> (Vec<Primitive>, impl FnMut() -> f32) {
        let mut state = 0x2545_f491u32;
        let mut uniform = move || {
            state = state.wrapping_mul(747_796_405).wrapping_add(2_891_336_453);
            (state >> 8) as f32 / (1u32 << 24) as f32
        };
        let mut prims = Vec::with_capacity(count);
        while prims.len() < count {
            let base = Vec3::new(uniform(), uniform(), uniform());
            let mut corner = || base + 0.05 * (Vec3::new(uniform(), uniform(), uniform()) - 0.5);
            let p = [corner(), corner(), corner()];
            let n = (p[1] - p[0]).cross(p[2] - p[0]);
            if n.length() > 1e-6 {
                prims.push(Primitive {
                    shape: Shape::Triangle(Triangle {
                        p,
                        n: n.normalize(),
                    }),
                    material: 0,
                    light: NO_LIGHT,
                    attributes: NO_ATTRIBUTES,
                });
            }
        }
        (prims, uniform)
    }

    #[test]
    fn simd_node_test_hits_what_obvhs_hits() {
        let (prims, mut uniform) = soup(5_000);
        let geometry = Geometry::build(prims);
        let bvh = geometry.bvh.as_ref().unwrap();
        let mut hits = 0usize;
        for _ in 0..2_000 {
            let org = Vec3::new(uniform(), uniform(), uniform()) * 1.4 - 0.2;
            let dir = (Vec3::new(uniform(), uniform(), uniform()) - 0.5).normalize();
            let dir = positive_zeros(dir);
            let tmax = if uniform() < 0.5 {
                f32::INFINITY
            } else {
                uniform()
            };
            let ray = Ray::new(to_a(org), to_a(dir), 0.0, tmax);
            let oct = octant_inv4(ray.direction);
            for node in &bvh.nodes {
                let mask = node.intersect_ray(&ray, oct);
                #[cfg_attr(not(target_arch = "x86_64"), allow(unused_variables))]
                let (sse, entry) = node_entries(node, &ray, oct);
                assert_eq!(sse, mask);
                // The eight-wide test, where the CPU has it: the same
                // mask and the same entry distances, bit for bit.
                #[cfg(target_arch = "x86_64")]
                if let Some(avx2) = Avx2Nodes::detect() {
                    let (wide, wide_entry) = avx2.entries(node, &ray, oct);
                    assert_eq!(wide, mask);
                    assert_eq!(wide_entry.map(f32::to_bits), entry.map(f32::to_bits));
                }
                hits += (mask != 0) as usize;
            }
        }
        assert!(
            hits > 5_000,
            "the rays hit too few nodes to test anything: {hits}"
        );
    }

    #[test]
    fn large_geometry_traversal_changes_no_hit() {
        let (prims, mut uniform) = soup(20_000);
        let mut plain = Geometry::build(prims.clone());
        let mut large = Geometry::build(prims);
        (plain.large, large.large) = (false, true);
        let (mut a, mut b) = (plain.scratch(), large.scratch());
        let mut hits = 0;
        for _ in 0..20_000 {
            let org = Vec3::new(uniform(), uniform(), uniform()) * 1.4 - 0.2;
            let dir = (Vec3::new(uniform(), uniform(), uniform()) - 0.5).normalize();
            let tmax = 2.0 * uniform();
            let (h0, h1) = (
                plain.intersect(org, dir, tmax, &mut a),
                large.intersect(org, dir, tmax, &mut b),
            );
            let key =
                |h: Option<Hit>| h.map(|h| (h.t.to_bits(), h.prim, h.b1.to_bits(), h.b2.to_bits()));
            assert_eq!(key(h0), key(h1), "ray {org} + t {dir}");
            hits += h0.is_some() as u32;
            let blocked = plain.occluded(org, dir, tmax, &mut a);
            assert_eq!(blocked, large.occluded(org, dir, tmax, &mut b));
            // Walks with the eight-wide node test, where the CPU has it.
            #[cfg(target_arch = "x86_64")]
            if let Some(avx2) = Avx2Nodes::detect() {
                let h2 = large.intersect_with(avx2, org, dir, tmax, &mut b);
                assert_eq!(key(h0), key(h2), "ray {org} + t {dir}, AVX2 nodes");
                assert_eq!(blocked, large.occluded_with(avx2, org, dir, tmax, &mut b));
            }
        }
        assert!(
            hits > 2_000,
            "{hits} hits: the rays should meet the soup often"
        );
    }

    #[test]
    fn interleaved_walks_find_what_each_ray_finds_alone() {
        let (prims, mut uniform) = soup(20_000);
        let mut geometry = Geometry::build(prims);
        geometry.large = true;
        let rays: Vec<(Vec3, Vec3, f32)> = (0..5_000)
            .map(|_| {
                let org = Vec3::new(uniform(), uniform(), uniform()) * 1.4 - 0.2;
                let dir = (Vec3::new(uniform(), uniform(), uniform()) - 0.5).normalize();
                let tmax = if uniform() < 0.3 {
                    f32::INFINITY
                } else {
                    2.0 * uniform()
                };
                (org, dir, tmax)
            })
            .collect();
        let key =
            |h: Option<Hit>| h.map(|h| (h.t.to_bits(), h.prim, h.b1.to_bits(), h.b2.to_bits()));
        let mut scratch = geometry.scratch();
        let alone: Vec<_> = rays
            .iter()
            .map(|&(o, d, t)| key(geometry.intersect(o, d, t, &mut scratch)))
            .collect();
        let blocked_alone: Vec<bool> = rays
            .iter()
            .map(|&(o, d, t)| geometry.occluded(o, d, t, &mut scratch))
            .collect();
        // Whole lists, and lists shorter than the number of walks.
        for chunk in [rays.len(), 3] {
            let (mut together, mut blocked) = (vec![None; rays.len()], vec![None; rays.len()]);
            for (c, part) in rays.chunks(chunk).enumerate() {
                let base = c * chunk;
                let mut todo = part.iter().enumerate();
                let mut next = || {
                    todo.next()
                        .map(|(i, &(o, d, t))| ((base + i) as u32, o, d, t))
                };
                geometry.walk_all::<false, _>(SseNodes, &mut scratch, &mut next, |i, hit| {
                    assert!(
                        together[i as usize].replace(key(hit)).is_none(),
                        "ray {i} ended twice"
                    );
                });
                let mut todo = part.iter().enumerate();
                let next = || {
                    todo.next()
                        .map(|(i, &(o, d, t))| ((base + i) as u32, o, d, t))
                };
                geometry.walk_all::<true, _>(SseNodes, &mut scratch, next, |i, hit| {
                    blocked[i as usize] = Some(hit.is_some());
                });
            }
            let together: Vec<_> = together
                .into_iter()
                .map(|h| h.expect("every ray ends"))
                .collect();
            assert_eq!(together, alone);
            let blocked: Vec<bool> = blocked
                .into_iter()
                .map(|b| b.expect("every ray ends"))
                .collect();
            assert_eq!(blocked, blocked_alone);
        }
        let hits = alone.iter().filter(|h| h.is_some()).count();
        assert!(
            hits > 500 && hits < 4_500,
            "{hits} hits: too few or too many to test anything"
        );
    }

    #[test]
    fn only_geometry_beyond_the_caches_counts_as_large() {
        let (small, _) = soup(1_000);
        assert!(!Geometry::build(small).large);
        // 64-byte primitives: 80k of them alone are over 4 MiB.
        let (large, _) = soup(80_000);
        assert!(Geometry::build(large).large);
    }

    /// The nearest hit along `org + t·dir`, t in (0, tmax), over every
    /// primitive: what any traversal must find.
    fn brute_force(prims: &[Primitive], org: Vec3, dir: Vec3, tmax: f32) -> Option<f32> {
        let mut shear = None;
        prims.iter().fold(None, |nearest, p| {
            intersect_primitive(p, org, dir, &mut shear, 0.0, nearest.unwrap_or(tmax))
                .map(|h| h.0)
                .or(nearest)
        })
    }

    /// Rays from random origins within `reach` of the origin through
    /// points of each primitive: its centroid, random points of it, and
    /// points near each of its corners (a sliver reaching 10¹¹ away has
    /// its centroid and most of its points far off; near its other corners
    /// it is among the rest of the scene). Unit directions.
    fn rays_at(prims: &[Primitive], reach: f32, per_primitive: usize) -> Vec<(Vec3, Vec3)> {
        let mut state = 0x9e37_79b9u32;
        let mut uniform = move || {
            state = state.wrapping_mul(747_796_405).wrapping_add(2_891_336_453);
            (state >> 8) as f32 / (1u32 << 24) as f32
        };
        let mut rays = Vec::new();
        for prim in prims {
            for k in 0..per_primitive {
                let org = (Vec3::new(uniform(), uniform(), uniform()) * 2.0 - 1.0) * reach;
                let target = match prim.shape {
                    Shape::Triangle(t) => {
                        let (corner, weights) = match k % 3 {
                            0 => (0, Vec3::splat(1.0 / 3.0)),
                            1 => {
                                let (a, b) = (uniform(), uniform());
                                let (a, b) = if a + b > 1.0 {
                                    (1.0 - a, 1.0 - b)
                                } else {
                                    (a, b)
                                };
                                (0, Vec3::new(1.0 - a - b, a, b))
                            }
                            _ => {
                                // Within 10⁻¹² to 1 of the way to the other corners.
                                let mut near =
                                    || uniform() * 10f32.powi(-((13.0 * uniform()) as i32));
                                let (a, b) = (near(), near());
                                (k / 3 % 3, Vec3::new(1.0 - a - b, a, b))
                            }
                        };
                        let [p0, p1, p2] = [0, 1, 2].map(|i| t.p[(corner + i) % 3]);
                        p0 + weights.y * (p1 - p0) + weights.z * (p2 - p0)
                    }
                    _ => {
                        let b = prim.aabb();
                        let u = Vec3::new(uniform(), uniform(), uniform());
                        Vec3::from(b.min) + u * Vec3::from(b.max - b.min)
                    }
                };
                let dir = (target - org).normalize();
                if dir.is_finite() && (target - org).length() > 1e-2 {
                    rays.push((org, dir));
                }
            }
        }
        rays
    }

    /// The rays of `rays` on which a traversal of `prims`' BVH disagrees
    /// with brute force: the closest hit's distance (obvhs' node test, our
    /// walks with the SSE and, where the CPU has it, the AVX2 node test),
    /// and the shadow test just beyond and just short of that hit.
    fn disagreements(prims: Vec<Primitive>, rays: &[(Vec3, Vec3)]) -> Vec<String> {
        let plain = Geometry::build(prims);
        let mut walked = Geometry::build(plain.primitives().to_vec());
        walked.large = true;
        let prims = plain.primitives();
        let mut scratch = plain.scratch();
        let mut wrong = Vec::new();
        for &(org, dir) in rays {
            let want = brute_force(prims, org, dir, f32::INFINITY);
            let mut got = vec![
                (
                    "obvhs",
                    plain.intersect(org, dir, f32::INFINITY, &mut scratch),
                ),
                (
                    "walk",
                    walked.intersect(org, dir, f32::INFINITY, &mut scratch),
                ),
            ];
            #[cfg(target_arch = "x86_64")]
            if let Some(avx2) = Avx2Nodes::detect() {
                let hit = walked.intersect_with(avx2, org, dir, f32::INFINITY, &mut scratch);
                got.push(("walk avx2", hit));
            }
            for (how, hit) in got {
                if hit.map(|h| h.t.to_bits()) != want.map(f32::to_bits) {
                    let got = hit.map(|h| h.t);
                    wrong.push(format!(
                        "{how}: ray {org} + t {dir}: {got:?}, brute force {want:?}"
                    ));
                }
            }
            let tmaxes = match want {
                Some(t) => vec![(t * 1.001, true), (t * 0.999, false)],
                None => vec![(f32::INFINITY, false)],
            };
            for (tmax, blocked) in tmaxes {
                for (how, geometry) in [("obvhs", &plain), ("walk", &walked)] {
                    if geometry.occluded(org, dir, tmax, &mut scratch) != blocked {
                        wrong.push(format!(
                            "{how}: shadow ray {org} + t {dir}, tmax {tmax}: blocked {}",
                            !blocked
                        ));
                    }
                }
            }
        }
        wrong
    }

    /// What of [`disagreements`] there is to report, if any.
    fn report(what: &str, prims: Vec<Primitive>, rays: &[(Vec3, Vec3)]) -> Option<String> {
        let wrong = disagreements(prims, rays);
        (!wrong.is_empty()).then(|| {
            format!(
                "{what}: {} answers to {} rays differ from brute force, e.g.\n{}",
                wrong.len(),
                rays.len(),
                wrong[..wrong.len().min(6)].join("\n")
            )
        })
    }

    fn triangle(p: [Vec3; 3]) -> Primitive {
        let n = (p[1] - p[0]).cross(p[2] - p[0]);
        Primitive {
            shape: Shape::Triangle(Triangle {
                p,
                n: n.normalize(),
            }),
            material: 0,
            light: NO_LIGHT,
            attributes: NO_ATTRIBUTES,
        }
    }

    /// A floor and a pyramid on it, and a sliver from the floor's edge to
    /// `far`: the fuzzer's scene (core/tests/fuzz_regressions.rs,
    /// `bvh-gltf-spike`), whose stray vertex was at y = −(2⁵³ + 2⁴⁷).
    fn pyramid_and_sliver(far: Vec3) -> Vec<Primitive> {
        let v = |x, y, z| Vec3::new(x, y, z);
        let apex = v(0.0, 1.2, 0.0);
        let base = [
            v(-0.5, 0.0, -0.5),
            v(0.5, 0.0, -0.5),
            v(0.5, 0.0, 0.5),
            v(-0.5, 0.0, 0.5),
        ];
        let mut prims: Vec<Primitive> = (0..4)
            .map(|i| triangle([base[i], base[(i + 1) % 4], apex]))
            .collect();
        prims.push(triangle([
            v(-1.0, 0.0, -1.0),
            v(1.0, 0.0, 1.0),
            v(1.0, 0.0, -1.0),
        ]));
        prims.push(triangle([
            v(-1.0, 0.0, -1.0),
            v(-1.0, 0.0, 1.0),
            v(1.0, 0.0, 1.0),
        ]));
        prims.push(triangle([v(-1.0, 0.0, -1.0), v(1.0, 0.0, -1.0), far]));
        prims
    }

    /// A sliver reaching far from a scene of unit size, as the fuzzer made
    /// them (one vertex coordinate's bits changed), at distances up to the
    /// largest the scene format accepts: where the root's extent dwarfs the
    /// rest, obvhs' quantisation rounded the rest's box onto a plane or
    /// beside it, and rays missed the pyramid and the floor.
    #[test]
    fn geometry_beside_a_far_reaching_sliver_is_found() {
        let far = [
            // The fuzzer's −(2⁵³ + 2⁴⁷), scaled into range: the box of
            // everything else was quantised to the plane y = 0.
            Vec3::new(1.0, -(2f32.powi(39) + 2f32.powi(33)), -1.0037),
            // usdc-13's −2⁴⁷ along x, in range: that box was put at x ≥ 0.
            Vec3::new(-2f32.powi(39), 0.5, 0.3),
            Vec3::new(0.7, 2f32.powi(30), 0.2),
            Vec3::new(3.1e11, -2.7e11, 9.9e11),
            Vec3::new(-1.0, 0.0, 1e12),
            Vec3::new(1.0, 2f32.powi(20), -1.0),
        ];
        let wrong: Vec<String> = far
            .into_iter()
            .filter_map(|far| {
                let prims = pyramid_and_sliver(far);
                let rays = [rays_at(&prims, 5.0, 300), rays_at(&prims, 100.0, 300)].concat();
                report(&format!("sliver to {far}"), prims, &rays)
            })
            .collect();
        assert!(wrong.is_empty(), "{}", wrong.join("\n\n"));
    }

    #[test]
    fn a_soup_of_triangles_is_traversed_as_brute_force_finds_it() {
        let (prims, _) = soup(3_000);
        let rays = rays_at(&prims, 1.2, 3);
        if let Some(wrong) = report("soup", prims, &rays) {
            panic!("{wrong}");
        }
    }

    /// The margins [`requantise`] adds change no hit obvhs' own boxes got
    /// right: every answer is the same, bit for bit, on a soup whose
    /// traversal agrees with brute force (above).
    #[test]
    fn quantising_again_changes_no_hit_obvhs_found() {
        let (prims, mut uniform) = soup(3_000);
        let ours = Geometry::build(prims.clone());
        let mut aabbs: Vec<_> = prims.iter().map(Primitive::aabb).collect();
        break_ties(&mut aabbs);
        let params = BvhBuildParams::slow_build();
        let obvhs = obvhs::cwbvh::builder::build_cwbvh(&aabbs, params, &mut Default::default());
        let theirs = Geometry::with_tree(prims, obvhs);
        let (mut a, mut b) = (ours.scratch(), theirs.scratch());
        let key =
            |h: Option<Hit>| h.map(|h| (h.t.to_bits(), h.prim, h.b1.to_bits(), h.b2.to_bits()));
        let mut hits = 0;
        for _ in 0..20_000 {
            let org = Vec3::new(uniform(), uniform(), uniform()) * 1.4 - 0.2;
            let dir = (Vec3::new(uniform(), uniform(), uniform()) - 0.5).normalize();
            let tmax = if uniform() < 0.5 {
                f32::INFINITY
            } else {
                uniform()
            };
            let hit = ours.intersect(org, dir, tmax, &mut a);
            assert_eq!(
                key(hit),
                key(theirs.intersect(org, dir, tmax, &mut b)),
                "{org} + t {dir}"
            );
            let blocked = ours.occluded(org, dir, tmax, &mut a);
            assert_eq!(
                blocked,
                theirs.occluded(org, dir, tmax, &mut b),
                "{org} + t {dir}"
            );
            hits += hit.is_some() as u32;
        }
        assert!(hits > 2_000, "{hits} hits: too few to test anything");
    }

    /// The fuzzer's scenes that made obvhs' debug validation fail
    /// (core/tests/fuzz_regressions.rs): those the scene format accepts
    /// are traversed as brute force finds them.
    #[test]
    fn fuzzed_bvh_scenes_are_traversed_as_brute_force_finds_them() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../fuzz/regressions");
        let (mut built, mut wrong) = (0, Vec::new());
        for entry in std::fs::read_dir(&dir).unwrap() {
            let path = entry.unwrap().path();
            let name = path.file_name().unwrap().to_string_lossy().to_string();
            if !name.starts_with("bvh-") {
                continue;
            }
            let bytes = std::fs::read(&path).unwrap();
            let limits = crate::import::ImportLimits::default();
            let Ok(scene) = crate::import::load(Some(&name), &bytes, &limits)
                .map_err(|e| e.to_string())
                .and_then(|desc| crate::Scene::build(&desc).map_err(|e| e.to_string()))
            else {
                continue;
            };
            let prims = scene.geometry.primitives().to_vec();
            let rays = [rays_at(&prims, 5.0, 300), rays_at(&prims, 100.0, 300)].concat();
            wrong.extend(report(&name, prims, &rays));
            built += 1;
        }
        assert!(built >= 1, "no fuzzed BVH scene builds: nothing was tested");
        assert!(wrong.is_empty(), "{}", wrong.join("\n\n"));
    }
}
