//! Counter-based sampling: every random number is a pure function of
//! (seed, pixel, sample index, dimension) — the determinism contract.
//!
//! Dimensions come in groups of four. Each group is a 4-D Sobol sequence,
//! Owen-scrambled and index-shuffled with hash-based nested uniform
//! scrambling (Burley 2020, "Practical Hash-based Owen Scrambling", JCGT 9(4)),
//! seeded by (seed, pixel, group). Prefixes of any power-of-two length are
//! stratified nets, yet nothing depends on a total sample count declared up
//! front: sample 1000 of a pixel is the same number whether the job asked for
//! 1024 samples at once or was extended to them later.

#[cfg(target_arch = "x86_64")]
pub(crate) mod lanes;

/// Sobol direction numbers for dimensions 0–3 (Joe & Kuo 2008 primitive
/// polynomials; dimension 0 is van der Corput), built at compile time.
const DIRECTIONS: [[u32; 32]; 4] = {
    let mut v = [[0u32; 32]; 4];
    let mut k = 0;
    while k < 32 {
        v[0][k] = 1 << (31 - k);
        k += 1;
    }
    // (degree s, coefficients a, initial m) for Joe–Kuo dimensions 2, 3, 4.
    let params: [(usize, u32, [u32; 3]); 3] =
        [(1, 0, [1, 0, 0]), (2, 1, [1, 3, 0]), (3, 1, [1, 3, 1])];
    let mut d = 0;
    while d < 3 {
        let (s, a, m) = params[d];
        let mut k = 0;
        while k < 32 {
            if k < s {
                v[d + 1][k] = m[k] << (31 - k);
            } else {
                let mut x = v[d + 1][k - s] ^ (v[d + 1][k - s] >> s);
                let mut j = 1;
                while j < s {
                    if (a >> (s - 1 - j)) & 1 == 1 {
                        x ^= v[d + 1][k - j];
                    }
                    j += 1;
                }
                v[d + 1][k] = x;
            }
            k += 1;
        }
        d += 1;
    }
    v
};

/// [`DIRECTIONS`] bit-reversed, and indexed by the bit of a bit-reversed
/// index: `REVERSED[d][31 − k] = reverse(DIRECTIONS[d][k])`. Owen scrambling
/// works on reversed bits, so computing in the reversed domain saves two
/// bit reversals per value.
const REVERSED: [[u32; 32]; 4] = {
    let mut r = [[0u32; 32]; 4];
    let mut d = 0;
    while d < 4 {
        let mut k = 0;
        while k < 32 {
            r[d][31 - k] = DIRECTIONS[d][k].reverse_bits();
            k += 1;
        }
        d += 1;
    }
    r
};

/// [`REVERSED`] folded into byte tables: `BYTE_TABLES[j][b]` is the XOR of
/// the four dimensions' reversed direction numbers for the set bits of byte
/// value `b` at byte `j` of a reversed index. Four lookups replace a loop
/// over up to 32 set bits (the shuffled index is a full 32-bit number), for
/// the same values: XOR is associative. 16 KiB, built at compile time.
const BYTE_TABLES: [[[u32; 4]; 256]; 4] = {
    let mut t = [[[0u32; 4]; 256]; 4];
    let mut j = 0;
    while j < 4 {
        let mut b = 0;
        while b < 256 {
            let mut bit = 0;
            while bit < 8 {
                if (b >> bit) & 1 == 1 {
                    let mut d = 0;
                    while d < 4 {
                        t[j][b][d] ^= REVERSED[d][8 * j + bit];
                        d += 1;
                    }
                }
                bit += 1;
            }
            b += 1;
        }
        j += 1;
    }
    t
};

/// The four dimensions of Sobol point `reverse(rev_index)`, each bit-reversed.
#[inline]
fn sobol4_reversed(rev_index: u32) -> [u32; 4] {
    let mut x = [0u32; 4];
    for (j, table) in BYTE_TABLES.iter().enumerate() {
        let row = &table[((rev_index >> (8 * j)) & 0xff) as usize];
        for d in 0..4 {
            x[d] ^= row[d];
        }
    }
    x
}

#[cfg(test)]
fn sobol(index: u32, dim: usize) -> u32 {
    sobol4_reversed(index.reverse_bits())[dim].reverse_bits()
}

/// Laine–Karras-style hash permutation (constants from Vegdahl's improved
/// variant): only lower bits affect higher ones, so after bit reversal it is
/// a nested uniform (Owen) scramble.
#[inline]
fn lk_permutation(mut x: u32, seed: u32) -> u32 {
    x ^= x.wrapping_mul(0x3d20adea);
    x = x.wrapping_add(seed);
    x = x.wrapping_mul((seed >> 16) | 1);
    x ^= x.wrapping_mul(0x05526c56);
    x ^= x.wrapping_mul(0x53a22864);
    x
}

/// 64-bit finaliser of MurmurHash3: a strong avalanche for seed mixing.
#[inline]
fn mix64(mut x: u64) -> u64 {
    x ^= x >> 33;
    x = x.wrapping_mul(0xff51afd7ed558ccd);
    x ^= x >> 33;
    x = x.wrapping_mul(0xc4ceb9fe1a85ec53);
    x ^= x >> 33;
    x
}

/// Wellons' `lowbias32` (2-round multiply–xorshift; bias 0.17 in his
/// avalanche measure): a bijection on `u32` with a strong avalanche, for the
/// per-group keys and scramble seeds. 32-bit products are one instruction
/// in eight AVX2 lanes; the 64-bit ones of [`mix64`] took three each and
/// were a third of the lane sampler's time.
#[inline(always)]
fn hash32(mut x: u32) -> u32 {
    x ^= x >> 16;
    x = x.wrapping_mul(0x7feb352d);
    x ^= x >> 15;
    x = x.wrapping_mul(0x846ca68b);
    x ^ (x >> 16)
}

/// What tells a group's four scramble seeds apart: `hash32(key ^ SALT[d])`.
const SALT: [u32; 4] = [0x68e31da4, 0xb5297a4d, 0x1b56c4e9, 0x7f4a7c15];

#[inline]
fn to_unit(x: u32) -> f32 {
    // 24 bits: every value is exactly representable and < 1.
    (x >> 8) as f32 * (1.0 / (1u32 << 24) as f32)
}

/// The random numbers of one sample of one pixel.
#[derive(Clone, Copy, Debug, Default)]
pub(crate) struct Sampler {
    /// Hash of (seed, pixel): what makes pixels decorrelated.
    pixel_key: u64,
    /// The sample index within the pixel, bit-reversed: the domain in
    /// which the index is shuffled (reversed once here, not once per group).
    rev_index: u32,
}

/// What all samples of one pixel share: hashed once per pixel, not once
/// per sample.
#[derive(Clone, Copy, Debug)]
pub(crate) struct PixelSampler {
    pixel_key: u64,
}

impl PixelSampler {
    #[inline]
    pub(crate) fn new(seed: u64, x: u32, y: u32) -> PixelSampler {
        let pixel = ((x as u64) << 32) | y as u64;
        PixelSampler {
            pixel_key: mix64(mix64(seed ^ 0x9e3779b97f4a7c15).wrapping_add(pixel)),
        }
    }

    /// Sample `index` of the pixel.
    #[inline]
    pub(crate) fn sample(self, index: u32) -> Sampler {
        Sampler {
            pixel_key: self.pixel_key,
            rev_index: index.reverse_bits(),
        }
    }
}

impl Sampler {
    #[inline]
    pub(crate) fn new(seed: u64, x: u32, y: u32, index: u32) -> Sampler {
        PixelSampler::new(seed, x, y).sample(index)
    }

    /// Dimensions `4·group .. 4·group + 4` of this sample, in [0, 1).
    #[inline(always)]
    pub(crate) fn group(&self, group: u32) -> [f32; 4] {
        // The group's key: one avalanche of the group offset by one half of
        // the pixel key, then the other half. For one pixel, distinct groups
        // get distinct keys (each step is a bijection of the group number).
        // One avalanche deep: `vpmulld` has a latency of 10 cycles, and the
        // whole group is a chain of them.
        let (lo, hi) = (self.pixel_key as u32, (self.pixel_key >> 32) as u32);
        let key = hash32(lo.wrapping_add(group)) ^ hi;
        // Nested uniform scramble of the index (the shuffle), kept reversed…
        let rev_shuffled = lk_permutation(self.rev_index, key);
        // …so the Sobol values come out reversed, ready for their own scramble.
        let x = sobol4_reversed(rev_shuffled);
        std::array::from_fn(|d| {
            let seed = hash32(key ^ SALT[d]);
            to_unit(lk_permutation(x[d], seed).reverse_bits())
        })
    }

    /// Number `dim` of this sample's unstratified numbers, in [0, 1): one
    /// 64-bit avalanche of (pixel key, sample index, `dim`), a pure
    /// function of them like every other number here, but no part of a
    /// Sobol point. For decisions whose stratification buys nothing
    /// measurable, at a fraction of a group's cost: Russian roulette deep in
    /// a path, where drawing a whole group for its one number was 7 % of
    /// the Cornell box's render loop (perf).
    #[inline(always)]
    pub(crate) fn hashed(&self, dim: u32) -> f32 {
        // The odd multiplier is a bijection, so distinct (index, dim) pairs
        // of one pixel reach the avalanche as distinct inputs.
        let coordinates =
            ((self.rev_index as u64) << 32 | dim as u64).wrapping_mul(0x9e3779b97f4a7c15);
        to_unit(mix64(self.pixel_key ^ coordinates) as u32)
    }

    /// Dimension `dim` of this sample, in [0, 1) (prefer [`group`](Self::group) on hot paths).
    #[cfg(test)]
    pub(crate) fn get(&self, dim: u32) -> f32 {
        self.group(dim >> 2)[(dim & 3) as usize]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sobol_dimension_1_matches_published_direction_numbers() {
        let expected = [
            0x80000000u32,
            0xc0000000,
            0xa0000000,
            0xf0000000,
            0x88000000,
        ];
        assert_eq!(&DIRECTIONS[1][..5], &expected);
        // Points 1, 2, 3 of dimension 1: 1/2, 3/4, 1/4.
        assert_eq!(
            [sobol(1, 1), sobol(2, 1), sobol(3, 1)],
            [0x80000000, 0xc0000000, 0x40000000]
        );
    }

    #[test]
    fn values_are_a_pure_function_of_their_coordinates() {
        let a = Sampler::new(7, 3, 4, 100).get(9);
        let b = Sampler::new(7, 3, 4, 100).get(9);
        assert_eq!(a.to_bits(), b.to_bits());
        assert_ne!(a, Sampler::new(8, 3, 4, 100).get(9));
        assert_ne!(a, Sampler::new(7, 4, 3, 100).get(9));
    }

    #[test]
    fn first_16_samples_stratify_every_4x4_cell_of_each_pair() {
        for pair in [0u32, 2, 4, 6] {
            let mut cells = [0u32; 16];
            for i in 0..16 {
                let s = Sampler::new(42, 10, 20, i);
                let (u, v) = (s.get(pair), s.get(pair + 1));
                assert!((0.0..1.0).contains(&u) && (0.0..1.0).contains(&v));
                cells[(u * 4.0) as usize * 4 + (v * 4.0) as usize] += 1;
            }
            assert!(
                cells.iter().all(|&c| c == 1),
                "dims {pair},{}: {cells:?}",
                pair + 1
            );
        }
    }

    #[test]
    fn hashed_numbers_are_uniform_and_independent_of_the_groups() {
        let n = 1 << 14;
        let mut cells = [0u32; 16];
        let mut product = 0.0f64;
        for i in 0..n {
            let s = Sampler::new(3, 7, 9, i);
            let h = s.hashed(5);
            assert!((0.0..1.0).contains(&h));
            cells[(h * 16.0) as usize] += 1;
            // Against the group dimension the same vertex reads beside it.
            product += (h as f64 - 0.5) * (s.get(4) as f64 - 0.5);
        }
        let expected = n as f64 / 16.0;
        let chi2: f64 = cells
            .iter()
            .map(|&c| (c as f64 - expected).powi(2) / expected)
            .sum();
        // 15 degrees of freedom: P(χ² > 37.7) = 0.001.
        assert!(chi2 < 37.7, "{cells:?}");
        // Correlation of uniforms: standard deviation 1/12/√n ≈ 6.5e-4.
        assert!((product / n as f64).abs() < 4e-3, "{product}");
        assert_ne!(
            Sampler::new(3, 7, 9, 1).hashed(5),
            Sampler::new(3, 7, 9, 1).hashed(6)
        );
    }

    #[test]
    fn mean_over_many_samples_is_one_half() {
        for dim in 0..12 {
            let n = 4096;
            let mean: f64 = (0..n)
                .map(|i| Sampler::new(1, 5, 6, i).get(dim) as f64)
                .sum::<f64>()
                / n as f64;
            assert!((mean - 0.5).abs() < 0.01, "dim {dim}: {mean}");
        }
    }
}
