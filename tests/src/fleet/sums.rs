//! The sums a simulated worker returns: valid `TileSums` that are a pure
//! function of (job seed, pixel, sample range), computed in closed form.
//!
//! Every pixel's sample `i` is given the fixed-point value `a + b·i` per
//! channel (r, g, b and luminance²), with `a` and `b` drawn from a hash of
//! (seed, pixel, channel). A range `[f, f + n)` then sums to
//! `n·a + b·(n·f + n(n−1)/2)`: four multiplications per channel instead of
//! `n` samples, so 2,000 simulated workers cost the simulator almost no CPU,
//! yet the sums still depend on the pixel and on where the range lies, not
//! only on its length. Because they are a pure function, an audit (another
//! worker re-rendering a merged task) and a duplicate result give the same
//! bits, exactly as the real renderer does; and because a range's sum is the
//! sum of its samples' values, `[0, 64)` equals `[0, 32) + [32, 64)`.
//!
//! The values are not radiance of any scene, and Σ luminance² is not the
//! square of the channels' luminance: the coordinator checks neither (it
//! cannot), only sizes, signs and sample counts, and those are honest.

use farm_core::{PixelSums, SampleRange, TileRect, TileSums};

/// Largest per-sample base value: 2⁴⁷ fixed-point units, i.e. radiance
/// below 0.5, a plausible pixel.
const BASE_BITS: u32 = 47;
/// Largest per-sample increment, in fixed-point units (~2⁻³² radiance per
/// sample index: invisible in an image, but it makes a range's sum depend
/// on its first sample).
const SLOPE_MASK: u64 = 0xffff;

/// SplitMix64's finaliser: a bijective 64-bit avalanche.
fn mix(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// `(a, b)` of one channel of one pixel.
fn coefficients(seed: u64, x: u32, y: u32, channel: u64) -> (i128, i128) {
    let pixel = (u64::from(y) << 32) | u64::from(x);
    let h = mix(mix(seed ^ mix(pixel)) ^ channel.wrapping_mul(0x9e37_79b9_7f4a_7c15));
    ((h >> (64 - BASE_BITS)) as i128, (h & SLOPE_MASK) as i128)
}

/// Σ_{i=first}^{first+count−1} (a + b·i), exactly.
fn range_sum(a: i128, b: i128, range: SampleRange) -> i128 {
    let (f, n) = (i128::from(range.first()), i128::from(range.count()));
    n * a + b * (n * f + n * (n - 1) / 2)
}

/// One pixel's sums over `range`.
pub fn pixel_sums(seed: u64, x: u32, y: u32, range: SampleRange) -> PixelSums {
    let channel = |c| {
        let (a, b) = coefficients(seed, x, y, c);
        range_sum(a, b, range)
    };
    PixelSums {
        rgb: [channel(0), channel(1), channel(2)],
        lum2: channel(3),
        count: range.count(),
    }
}

/// The tile's sums over `range`, as a real worker would return them.
pub fn tile_sums(seed: u64, rect: TileRect, range: SampleRange) -> TileSums {
    let mut pixels = Vec::with_capacity(rect.pixel_count());
    for y in rect.y()..rect.y() + rect.height() {
        for x in rect.x()..rect.x() + rect.width() {
            pixels.push(pixel_sums(seed, x, y, range));
        }
    }
    TileSums::from_pixels(rect, pixels).expect("one non-negative sum per pixel of the rect")
}

#[cfg(test)]
mod tests {
    use super::*;

    fn range(first: u32, count: u32) -> SampleRange {
        SampleRange::new(first, count).unwrap()
    }

    #[test]
    fn a_range_sums_to_the_sum_of_its_parts() {
        let rect = TileRect::new(64, 0, 17, 9).unwrap();
        let whole = tile_sums(7, rect, range(0, 96));
        let mut parts = tile_sums(7, rect, range(0, 32));
        parts.add(&tile_sums(7, rect, range(32, 64))).unwrap();
        assert_eq!(parts, whole);
    }

    #[test]
    fn the_coordinator_would_accept_them() {
        let rect = TileRect::new(0, 64, 64, 64).unwrap();
        let sums = tile_sums(1, rect, range(1024, 32));
        let decoded = TileSums::decode(rect, &sums.encode()).expect("sizes and signs are valid");
        decoded
            .check_samples(32)
            .expect("every pixel holds the range's samples");
        assert_eq!(decoded, sums);
    }

    #[test]
    fn they_depend_on_seed_pixel_and_where_the_range_lies() {
        let r = range(0, 32);
        let p = pixel_sums(1, 3, 4, r);
        assert_ne!(p, pixel_sums(2, 3, 4, r), "seed");
        assert_ne!(p, pixel_sums(1, 4, 3, r), "pixel");
        assert_ne!(p, pixel_sums(1, 3, 4, range(32, 32)), "first sample");
        assert_eq!(p, pixel_sums(1, 3, 4, r), "and nothing else");
    }

    #[test]
    fn the_largest_job_cannot_overflow_a_pixel() {
        // 2^20 spp (the farm's limit) of the largest values in one pixel.
        let p = pixel_sums(u64::MAX, u32::MAX, u32::MAX, range(0, 1 << 20));
        assert!(p.rgb.iter().chain([&p.lum2]).all(|&v| v >= 0));
    }
}
