//! [`Sampler::group`] for eight samples at once, one per AVX2 lane: the
//! ray packets' paths draw their vertices' numbers together.
//!
//! Every step is the scalar code's integer operation lane by lane (32-bit
//! multiplies with `vpmulld`, bit reversal from byte shuffles), and the final conversion is exact, so
//! each lane's numbers are the scalar group's bits. Only the Sobol table
//! lookups stay per lane: four 16-byte loads, already vector-wide.
//!
//! Measured on the Cornell box's render loop before this: a group cost
//! ~110 instructions per sample, about a tenth of the render's time
//! (perf, with the sampler kept out of line).

use std::arch::x86_64::*;

use super::{BYTE_TABLES, SALT, Sampler};
use crate::packet::{Avx2, LANES};

/// Eight samples' groups, dimension by dimension: `dims[d][l]` is
/// dimension d of lane l's group.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Groups {
    pub dims: [[f32; LANES]; 4],
}

impl Groups {
    /// Lane `l`'s group, as [`Sampler::group`] returns it.
    #[inline(always)]
    pub(crate) fn lane(&self, l: usize) -> [f32; 4] {
        [
            self.dims[0][l],
            self.dims[1][l],
            self.dims[2][l],
            self.dims[3][l],
        ]
    }
}

/// Eight samplers' groups: lane `l` gets `samplers[l].group(groups[l])`.
///
/// Inlined into the render loop's AVX2 copy, whose target features the
/// intrinsics need to compile to single instructions.
#[inline(always)]
pub(crate) fn groups(avx: Avx2, samplers: &[Sampler; LANES], groups: &[u32; LANES]) -> Groups {
    let _ = avx;
    // SAFETY: an `Avx2` token exists only on a CPU with AVX and AVX2, and
    // every load and store below stays inside the arrays it names.
    unsafe {
        let key = key(samplers, groups);
        let rev_index = _mm256_setr_epi32(
            samplers[0].rev_index as i32,
            samplers[1].rev_index as i32,
            samplers[2].rev_index as i32,
            samplers[3].rev_index as i32,
            samplers[4].rev_index as i32,
            samplers[5].rev_index as i32,
            samplers[6].rev_index as i32,
            samplers[7].rev_index as i32,
        );
        let rev_shuffled = lk_permutation(rev_index, key);
        let mut shuffled = [0u32; LANES];
        _mm256_storeu_si256(shuffled.as_mut_ptr().cast(), rev_shuffled);
        // The Sobol points, one 128-bit row of four dimensions per sample,
        // paired as (sample k, sample k + 4) and transposed to one register
        // per dimension, lanes in sample order.
        let r = [
            _mm256_set_m128i(sobol_row(shuffled[4]), sobol_row(shuffled[0])),
            _mm256_set_m128i(sobol_row(shuffled[5]), sobol_row(shuffled[1])),
            _mm256_set_m128i(sobol_row(shuffled[6]), sobol_row(shuffled[2])),
            _mm256_set_m128i(sobol_row(shuffled[7]), sobol_row(shuffled[3])),
        ];
        let t0 = _mm256_unpacklo_epi32(r[0], r[1]);
        let t1 = _mm256_unpacklo_epi32(r[2], r[3]);
        let t2 = _mm256_unpackhi_epi32(r[0], r[1]);
        let t3 = _mm256_unpackhi_epi32(r[2], r[3]);
        let x = [
            _mm256_unpacklo_epi64(t0, t1),
            _mm256_unpackhi_epi64(t0, t1),
            _mm256_unpacklo_epi64(t2, t3),
            _mm256_unpackhi_epi64(t2, t3),
        ];
        let scale = _mm256_set1_ps(1.0 / (1u32 << 24) as f32);
        let mut dims = [[0f32; LANES]; 4];
        for d in 0..4 {
            let seed = hash32(_mm256_xor_si256(key, _mm256_set1_epi32(SALT[d] as i32)));
            let v = reverse_bits(lk_permutation(x[d], seed));
            // `to_unit`: 24 bits, converted and scaled exactly.
            let u = _mm256_mul_ps(_mm256_cvtepi32_ps(_mm256_srli_epi32::<8>(v)), scale);
            _mm256_storeu_ps(dims[d].as_mut_ptr(), u);
        }
        Groups { dims }
    }
}

// The helpers are functions, not closures: a closure does not inherit the
// render loop's target features, so its intrinsics would stay calls.

/// The eight samples' group keys, as the scalar `group` derives them.
#[inline(always)]
unsafe fn key(samplers: &[Sampler; LANES], groups: &[u32; LANES]) -> __m256i {
    unsafe {
        let half = |l: usize, shift: u32| (samplers[l].pixel_key >> shift) as u32 as i32;
        let lo = _mm256_setr_epi32(
            half(0, 0),
            half(1, 0),
            half(2, 0),
            half(3, 0),
            half(4, 0),
            half(5, 0),
            half(6, 0),
            half(7, 0),
        );
        let hi = _mm256_setr_epi32(
            half(0, 32),
            half(1, 32),
            half(2, 32),
            half(3, 32),
            half(4, 32),
            half(5, 32),
            half(6, 32),
            half(7, 32),
        );
        let group = _mm256_loadu_si256(groups.as_ptr().cast());
        _mm256_xor_si256(hash32(_mm256_add_epi32(lo, group)), hi)
    }
}

/// `sobol4_reversed` of one (shuffled, reversed) index: four dimensions.
#[inline(always)]
unsafe fn sobol_row(rev_index: u32) -> __m128i {
    unsafe {
        let mut x = _mm_setzero_si128();
        for (j, table) in BYTE_TABLES.iter().enumerate() {
            let entry = &table[((rev_index >> (8 * j)) & 0xff) as usize];
            x = _mm_xor_si128(x, _mm_loadu_si128(entry.as_ptr().cast()));
        }
        x
    }
}

/// The scalar `hash32` per 32-bit lane.
#[inline(always)]
unsafe fn hash32(mut x: __m256i) -> __m256i {
    unsafe {
        x = _mm256_xor_si256(x, _mm256_srli_epi32::<16>(x));
        x = _mm256_mullo_epi32(x, _mm256_set1_epi32(0x7feb352d));
        x = _mm256_xor_si256(x, _mm256_srli_epi32::<15>(x));
        x = _mm256_mullo_epi32(x, _mm256_set1_epi32(0x846ca68bu32 as i32));
        _mm256_xor_si256(x, _mm256_srli_epi32::<16>(x))
    }
}

/// The scalar `lk_permutation` per 32-bit lane.
#[inline(always)]
unsafe fn lk_permutation(mut x: __m256i, seed: __m256i) -> __m256i {
    unsafe {
        x = _mm256_xor_si256(x, _mm256_mullo_epi32(x, _mm256_set1_epi32(0x3d20adea)));
        x = _mm256_add_epi32(x, seed);
        let odd = _mm256_or_si256(_mm256_srli_epi32::<16>(seed), _mm256_set1_epi32(1));
        x = _mm256_mullo_epi32(x, odd);
        x = _mm256_xor_si256(x, _mm256_mullo_epi32(x, _mm256_set1_epi32(0x05526c56)));
        _mm256_xor_si256(x, _mm256_mullo_epi32(x, _mm256_set1_epi32(0x53a22864)))
    }
}

/// Nibble n with its four bits reversed, for both 128-bit halves of a
/// byte shuffle.
const NIBBLES_REVERSED: [u8; 32] = {
    let mut t = [0u8; 32];
    let mut i = 0;
    while i < 32 {
        t[i] = ((i as u8) & 0xf).reverse_bits() >> 4;
        i += 1;
    }
    t
};

/// The same, moved to the high nibble.
const NIBBLES_REVERSED_HIGH: [u8; 32] = {
    let mut t = [0u8; 32];
    let mut i = 0;
    while i < 32 {
        t[i] = NIBBLES_REVERSED[i] << 4;
        i += 1;
    }
    t
};

/// `u32::reverse_bits` per lane: bytes reversed by one shuffle, the bits
/// of each byte by two nibble look-ups.
#[inline(always)]
unsafe fn reverse_bits(x: __m256i) -> __m256i {
    unsafe {
        let bytes = _mm256_setr_epi8(
            3, 2, 1, 0, 7, 6, 5, 4, 11, 10, 9, 8, 15, 14, 13, 12, 3, 2, 1, 0, 7, 6, 5, 4, 11, 10,
            9, 8, 15, 14, 13, 12,
        );
        let x = _mm256_shuffle_epi8(x, bytes);
        let to_high = _mm256_loadu_si256(NIBBLES_REVERSED_HIGH.as_ptr().cast());
        let to_low = _mm256_loadu_si256(NIBBLES_REVERSED.as_ptr().cast());
        let nibble = _mm256_set1_epi8(0x0f);
        let low = _mm256_and_si256(x, nibble);
        let high = _mm256_and_si256(_mm256_srli_epi16::<4>(x), nibble);
        _mm256_or_si256(
            _mm256_shuffle_epi8(to_high, low),
            _mm256_shuffle_epi8(to_low, high),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::packet::tests::avx2_or_say_why_not;

    #[test]
    fn eight_lanes_draw_the_scalar_groups_bits() {
        let Some(avx) = avx2_or_say_why_not() else {
            return;
        };
        let mut state = 0x1234_5678_9abc_def0u64;
        let mut next = || {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            state
        };
        for round in 0..20_000 {
            let samplers: [Sampler; LANES] = std::array::from_fn(|_| {
                let r = next();
                // Small indices and groups as well as arbitrary ones.
                let index = if round % 2 == 0 {
                    (r >> 40) as u32 & 0xff
                } else {
                    r as u32
                };
                Sampler::new(
                    next(),
                    (r >> 8) as u32 & 0xfff,
                    (r >> 20) as u32 & 0xfff,
                    index,
                )
            });
            let groups: [u32; LANES] = std::array::from_fn(|_| {
                let r = next();
                if round % 3 == 0 {
                    r as u32
                } else {
                    (r >> 50) as u32 & 31
                }
            });
            let lanes = super::groups(avx, &samplers, &groups);
            for l in 0..LANES {
                let scalar = samplers[l].group(groups[l]);
                assert_eq!(
                    lanes.lane(l).map(f32::to_bits),
                    scalar.map(f32::to_bits),
                    "lane {l}: {:?} group {}",
                    samplers[l],
                    groups[l]
                );
            }
        }
    }
}
