//! Two parallelograms per instruction where the CPU has AVX-512: a
//! packet's eight rays fill the low half of a 16-lane register and again
//! its high half, and the two halves are tested against two different
//! parallelograms at once.
//!
//! On the Cornell box, whose 18 primitives are all parallelograms, the
//! packet tests were a third of a render's time. An eight-lane test is
//! ~45 AVX instructions; the pair's 16-lane test is about as many
//! instructions for twice the work, but AVX-512 issues two 512-bit
//! operations per cycle where it issues three 256-bit ones, and the tests
//! wait on latency as much as on issue: measured (kernel bench, against
//! the eight-lane AVX-512 copy) closest hits 5 % and shadow rays 15 %
//! faster.
//!
//! Each lane computes [`crate::shape::intersect_parallelogram`]'s IEEE
//! operations in its order, as the eight-lane test does, so a hit's
//! distance and surface parameters are the same bits. The two halves are
//! merged as if the second parallelogram had been tested after the first:
//! it takes a lane only where it is strictly nearer (the earlier of equally
//! near hits wins, the tie rule of [`super`]).

use std::arch::x86_64::*;

use super::{F8, Lanes, M8};
use crate::shape::{EDGE_SLACK, Parallelogram};

/// Two parallelograms' constants, each over eight lanes: lanes 0–7 hold
/// the first one's, lanes 8–15 the second one's.
#[derive(Clone, Debug)]
#[repr(C, align(64))]
pub(super) struct ParallelogramPair {
    /// Corner x, y, z, normal x, y, z, then the dual basis' a1 and a2
    /// ([`Parallelogram::parts`]): one 64-byte load each.
    k: [[f32; 16]; 12],
    /// The two parallelograms' indices in the geometry, in test order.
    index: [u32; 2],
}

impl ParallelogramPair {
    pub(super) fn new(first: &(Parallelogram, u32), second: &(Parallelogram, u32)) -> Self {
        let mut k = [[0.0; 16]; 12];
        for (half, (q, _)) in [first, second].into_iter().enumerate() {
            let (corner, n, a1, a2) = q.parts();
            for (v, vector) in [corner, n, a1, a2].into_iter().enumerate() {
                for axis in 0..3 {
                    k[3 * v + axis][8 * half..8 * half + 8].fill(vector[axis]);
                }
            }
        }
        ParallelogramPair {
            k,
            index: [first.1, second.1],
        }
    }
}

// The helpers are functions, not closures: a closure does not inherit the
// AVX-512 copy's target features, so its intrinsics would stay calls.
// SAFETY (all of them): called only from the packet tests' AVX-512 copy.

/// The eight lanes twice: low half and high half.
#[inline(always)]
unsafe fn twice(x: F8) -> __m512 {
    unsafe {
        let x = x.raw();
        _mm512_insertf32x8::<1>(_mm512_castps256_ps512(x), x)
    }
}

/// `(a·b₀ + a·b₁) + a·b₂` with the pair's vector at `k[at..at + 3]`, as
/// glam's `dot` rounds it.
#[inline(always)]
unsafe fn dot(pair: &ParallelogramPair, at: usize, b: &[__m512; 3]) -> __m512 {
    unsafe {
        _mm512_add_ps(
            _mm512_add_ps(
                _mm512_mul_ps(load(pair, at), b[0]),
                _mm512_mul_ps(load(pair, at + 1), b[1]),
            ),
            _mm512_mul_ps(load(pair, at + 2), b[2]),
        )
    }
}

/// The pair's constant `i`.
#[inline(always)]
unsafe fn load(pair: &ParallelogramPair, i: usize) -> __m512 {
    unsafe { _mm512_load_ps(pair.k[i].as_ptr()) }
}

/// The high half of sixteen lanes.
#[inline(always)]
unsafe fn high(x: __m512) -> __m256 {
    unsafe { _mm512_extractf32x8_ps::<1>(x) }
}

/// The low half of sixteen lanes.
#[inline(always)]
unsafe fn low(x: __m512) -> __m256 {
    unsafe { _mm512_castps512_ps256(x) }
}

impl<const ANY: bool> Lanes<ANY> {
    /// [`Lanes::parallelogram`] for both of `pair`, first then second.
    ///
    /// # Safety
    /// The CPU must have AVX-512 F, VL and DQ (the caller is compiled for them).
    #[inline(always)]
    pub(super) unsafe fn parallelogram_pair(&mut self, pair: &ParallelogramPair) {
        unsafe {
            let org = [twice(self.org[0]), twice(self.org[1]), twice(self.org[2])];
            let dir = [twice(self.dir[0]), twice(self.dir[1]), twice(self.dir[2])];
            let rel = [
                _mm512_sub_ps(load(pair, 0), org[0]),
                _mm512_sub_ps(load(pair, 1), org[1]),
                _mm512_sub_ps(load(pair, 2), org[2]),
            ];
            let t = _mm512_div_ps(dot(pair, 3, &rel), dot(pair, 3, &dir));
            if ANY {
                // A shadow ray ends at its light: where neither plane
                // crosses any lane's segment, the rest of the test cannot
                // hit (the Cornell box's walls and its light itself, a
                // third of its primitives, for rays to the light).
                let ahead = _mm512_cmp_ps_mask::<_CMP_GT_OQ>(t, _mm512_setzero_ps());
                if _mm512_mask_cmp_ps_mask::<_CMP_LT_OQ>(ahead, t, twice(self.t)) == 0 {
                    return;
                }
            }
            let h = [
                _mm512_sub_ps(_mm512_mul_ps(dir[0], t), rel[0]),
                _mm512_sub_ps(_mm512_mul_ps(dir[1], t), rel[1]),
                _mm512_sub_ps(_mm512_mul_ps(dir[2], t), rel[2]),
            ];
            let (u, v) = (dot(pair, 6, &h), dot(pair, 9, &h));
            let lo = _mm512_set1_ps(-EDGE_SLACK);
            let hi = _mm512_set1_ps(1.0 + EDGE_SLACK);
            // Every condition but the distance so far, as a tree of ANDs:
            // nothing here waits for the primitives tested before.
            let ahead = _mm512_cmp_ps_mask::<_CMP_GT_OQ>(t, _mm512_setzero_ps());
            let inside = (_mm512_cmp_ps_mask::<_CMP_GE_OQ>(u, lo)
                & _mm512_cmp_ps_mask::<_CMP_LE_OQ>(u, hi))
                & (_mm512_cmp_ps_mask::<_CMP_GE_OQ>(v, lo)
                    & _mm512_cmp_ps_mask::<_CMP_LE_OQ>(v, hi));
            let hit = ahead & inside;
            if ANY {
                let nearer = _mm512_mask_cmp_ps_mask::<_CMP_LT_OQ>(hit, t, twice(self.t));
                self.found = self.found | M8::from_bits(nearer as u8 | (nearer >> 8) as u8);
                return;
            }
            // The candidates' distances, +∞ where they miss.
            let t = _mm512_mask_blend_ps(hit, _mm512_set1_ps(f32::INFINITY), t);
            let (first, second) = (low(t), high(t));
            // `minps` keeps its second operand unless the first is
            // strictly less: the pair's nearer hit, the first where they
            // tie, then that or the nearest so far, which wins ties. This
            // is what the second test after the first would have kept, and
            // the only step that waits for the primitives before.
            let second_nearer = _mm256_cmp_ps_mask::<_CMP_LT_OQ>(second, first);
            let pair_best = _mm256_min_ps(second, first);
            let taken = _mm256_cmp_ps_mask::<_CMP_LT_OQ>(pair_best, self.t.raw());
            self.t = F8::from_raw(_mm256_min_ps(pair_best, self.t.raw()));
            let prim = _mm256_mask_blend_ps(
                second_nearer,
                _mm256_castsi256_ps(_mm256_set1_epi32(pair.index[0] as i32)),
                _mm256_castsi256_ps(_mm256_set1_epi32(pair.index[1] as i32)),
            );
            let b1 = _mm256_mask_blend_ps(second_nearer, low(u), high(u));
            let b2 = _mm256_mask_blend_ps(second_nearer, low(v), high(v));
            self.prim = F8::from_raw(_mm256_mask_blend_ps(taken, self.prim.raw(), prim));
            self.b1 = F8::from_raw(_mm256_mask_blend_ps(taken, self.b1.raw(), b1));
            self.b2 = F8::from_raw(_mm256_mask_blend_ps(taken, self.b2.raw(), b2));
            self.found = self.found | M8::from_bits(taken);
        }
    }
}
