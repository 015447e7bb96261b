//! Exact accumulation of per-pixel sample sums.
//!
//! The determinism contract (`design.md`) asks that an image be the same bits
//! however its samples were split into passes, tiles, threads or machines, and
//! that `[0,64)` equal `[0,16) + [16,32) + [32,64)`. Floating-point addition is
//! not associative, so no float accumulator can promise that. We therefore
//! accumulate in **fixed point**: every sample value (an `f32`) is converted
//! exactly to an `i128` count of `2^-FRACTION_BITS` units and summed with
//! integer addition, which is associative and commutative. With 48 fraction
//! bits every `f32` ≥ 2^-24 converts losslessly (its ulp is ≥ 2^-47), values
//! below that round to the nearest 2^-48, and sums stay exact up to ~6·10^23,
//! far beyond any radiance a render produces.
//!
//! Because the sums are integers, a result on the wire cannot hold a NaN or an
//! infinity at all; validation checks what *can* go wrong: sizes, counts and
//! signs ([`TileSums::decode`], [`TileSums::check_samples`]).

use std::fmt;

use serde::{Deserialize, Serialize};
use thiserror::Error;

/// Fraction bits of the fixed-point sample sums.
pub const FRACTION_BITS: u32 = 48;
const SCALE: f64 = (1u64 << FRACTION_BITS) as f64;
/// Largest value one sample may contribute. Only overflow protection: no
/// physically meaningful render gets near it, so it never shapes an image.
/// Small enough that a pixel's sums cannot overflow before its sample
/// count does: u32::MAX samples of it sum to 10¹⁴·2⁴⁸·2³² ≈ 1.2·10³⁸ units,
/// below i128::MAX ≈ 1.7·10³⁸ (asserted below).
pub const MAX_SAMPLE_VALUE: f32 = 1.0e14;

/// Largest luminance whose square enters a pixel's Σ luminance² (the
/// noise estimate's second moment), for the same reason: (10⁷)² is about
/// [`MAX_SAMPLE_VALUE`]. Samples brighter than this count at this
/// luminance in the variance only; the image's sums are unaffected.
pub const MAX_VARIANCE_LUMINANCE: f64 = 1.0e7;

const _: () = {
    let samples = u32::MAX as f64;
    assert!(MAX_SAMPLE_VALUE as f64 * SCALE * samples + samples < i128::MAX as f64);
    assert!(
        MAX_VARIANCE_LUMINANCE * MAX_VARIANCE_LUMINANCE * SCALE * samples + samples
            < i128::MAX as f64
    );
};

/// Rec. 709 luminance weights, used for the noise estimate.
pub const LUMINANCE: [f32; 3] = [0.2126, 0.7152, 0.0722];

mod packed;
pub use packed::max_packed_bytes;

#[derive(Debug, Error, PartialEq, Eq)]
pub enum AccumError {
    #[error("tile {got} does not match tile {expected}")]
    RectMismatch { expected: TileRect, got: TileRect },
    #[error("tile {tile} does not lie inside {image}")]
    OutsideImage { tile: TileRect, image: TileRect },
    #[error("sum buffer has {got} bytes, a {rect} tile needs {expected}")]
    BufferSize {
        expected: usize,
        got: usize,
        rect: TileRect,
    },
    #[error("packed sums hold {got} pixels or a truncated one, a {rect} tile has {pixels}")]
    PackedSize {
        rect: TileRect,
        pixels: usize,
        got: usize,
    },
    #[error("pixel ({x}, {y}) of the packed sums is {width} bytes wide, at most 16")]
    PackedWidth { x: u32, y: u32, width: usize },
    #[error("pixel ({x}, {y}) has a negative sum")]
    NegativeSum { x: u32, y: u32 },
    #[error("pixel ({x}, {y}) has {got} samples, expected {expected}")]
    SampleCount {
        x: u32,
        y: u32,
        expected: u32,
        got: u32,
    },
    #[error("sample count overflow at pixel ({x}, {y})")]
    Overflow { x: u32, y: u32 },
}

/// A rectangle of pixels, `[x, x+width) × [y, y+height)`, never empty.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct TileRect {
    x: u32,
    y: u32,
    width: u32,
    height: u32,
}

impl TileRect {
    /// `None` when the rectangle is empty or its far edge overflows `u32`.
    pub fn new(x: u32, y: u32, width: u32, height: u32) -> Option<Self> {
        if width == 0 || height == 0 {
            return None;
        }
        x.checked_add(width)?;
        y.checked_add(height)?;
        Some(Self {
            x,
            y,
            width,
            height,
        })
    }
    /// The whole image as one rectangle.
    pub fn full(width: u32, height: u32) -> Option<Self> {
        Self::new(0, 0, width, height)
    }
    pub fn x(&self) -> u32 {
        self.x
    }
    pub fn y(&self) -> u32 {
        self.y
    }
    pub fn width(&self) -> u32 {
        self.width
    }
    pub fn height(&self) -> u32 {
        self.height
    }
    pub fn pixel_count(&self) -> usize {
        self.width as usize * self.height as usize
    }
    pub fn contains(&self, other: &TileRect) -> bool {
        other.x >= self.x
            && other.y >= self.y
            && other.x + other.width <= self.x + self.width
            && other.y + other.height <= self.y + self.height
    }
}

impl fmt::Display for TileRect {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}x{}+{}+{}", self.width, self.height, self.x, self.y)
    }
}

/// The fixed grid of tiles of an image: `tile_size`² tiles, edge tiles smaller.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct TileGrid {
    image: TileRect,
    tile_size: u32,
}

impl TileGrid {
    pub fn new(width: u32, height: u32, tile_size: u32) -> Option<Self> {
        if tile_size == 0 {
            return None;
        }
        Some(Self {
            image: TileRect::full(width, height)?,
            tile_size,
        })
    }
    pub fn image(&self) -> TileRect {
        self.image
    }
    pub fn tile_size(&self) -> u32 {
        self.tile_size
    }
    pub fn columns(&self) -> u32 {
        self.image.width.div_ceil(self.tile_size)
    }
    pub fn rows(&self) -> u32 {
        self.image.height.div_ceil(self.tile_size)
    }
    pub fn len(&self) -> usize {
        self.columns() as usize * self.rows() as usize
    }
    pub fn is_empty(&self) -> bool {
        false
    }
    /// Tile `index` in row-major order, `None` past the end.
    pub fn tile(&self, index: usize) -> Option<TileRect> {
        if index >= self.len() {
            return None;
        }
        let col = (index % self.columns() as usize) as u32;
        let row = (index / self.columns() as usize) as u32;
        let x = col * self.tile_size;
        let y = row * self.tile_size;
        TileRect::new(
            x,
            y,
            self.tile_size.min(self.image.width - x),
            self.tile_size.min(self.image.height - y),
        )
    }
    pub fn tiles(&self) -> impl Iterator<Item = TileRect> + '_ {
        (0..self.len()).filter_map(|i| self.tile(i))
    }
}

/// Sample indices `[first, first + count)`, never empty.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct SampleRange {
    first: u32,
    count: u32,
}

impl SampleRange {
    /// `None` when empty or when the end overflows `u32`.
    pub fn new(first: u32, count: u32) -> Option<Self> {
        if count == 0 {
            return None;
        }
        first.checked_add(count)?;
        Some(Self { first, count })
    }
    pub fn first(&self) -> u32 {
        self.first
    }
    pub fn count(&self) -> u32 {
        self.count
    }
    /// One past the last sample index.
    pub fn end(&self) -> u32 {
        self.first + self.count
    }
}

impl fmt::Display for SampleRange {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "[{}, {})", self.first, self.end())
    }
}

/// The fixed pass grid of a job: pass k covers `[k·P, (k+1)·P)`, clipped to
/// the target spp. Extending a job only appends passes to this grid.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct PassGrid {
    pass_spp: u32,
    target_spp: u32,
}

impl PassGrid {
    pub fn new(pass_spp: u32, target_spp: u32) -> Option<Self> {
        (pass_spp > 0 && target_spp > 0).then_some(Self {
            pass_spp,
            target_spp,
        })
    }
    pub fn pass_spp(&self) -> u32 {
        self.pass_spp
    }
    pub fn target_spp(&self) -> u32 {
        self.target_spp
    }
    pub fn len(&self) -> u32 {
        self.target_spp.div_ceil(self.pass_spp)
    }
    pub fn is_empty(&self) -> bool {
        false
    }
    /// Pass `k`, `None` past the target.
    pub fn pass(&self, k: u32) -> Option<SampleRange> {
        let first = k.checked_mul(self.pass_spp)?;
        if first >= self.target_spp {
            return None;
        }
        SampleRange::new(first, self.pass_spp.min(self.target_spp - first))
    }
    pub fn passes(&self) -> impl Iterator<Item = SampleRange> + '_ {
        (0..self.len()).filter_map(|k| self.pass(k))
    }
}

/// The sums of one pixel: what the farm moves and merges.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct PixelSums {
    /// Σ radiance per channel, fixed point (see the module docs).
    pub rgb: [i128; 3],
    /// Σ luminance², fixed point, for the per-pixel variance.
    pub lum2: i128,
    /// Number of samples summed.
    pub count: u32,
}

#[inline]
fn to_fixed(v: f32) -> i128 {
    // `as` saturates and maps NaN to 0; callers never pass NaN (the
    // integrators guard their estimators), the clamp bounds the sum
    // ([`MAX_SAMPLE_VALUE`]).
    round_non_negative(v.clamp(0.0, MAX_SAMPLE_VALUE) as f64 * SCALE)
}

/// `x.round() as i128` for x ≥ 0, without the library calls (`round` and
/// the f64 → i128 conversion were 1.7 % of a cornell-box render's time):
/// values below 2⁶² — every sample under 16,384 — are truncated through
/// i64 and rounded half away from zero by their exact fraction.
#[inline]
fn round_non_negative(x: f64) -> i128 {
    if x < (1u64 << 62) as f64 {
        let t = x as i64;
        // Exact: below 2⁵³ both are exact, above it x is an integer.
        let fraction = x - t as f64;
        (t + (fraction >= 0.5) as i64) as i128
    } else {
        x.round() as i128
    }
}

#[inline]
fn from_fixed(v: i128) -> f64 {
    v as f64 / SCALE
}

impl PixelSums {
    /// Adds one sample's radiance. Negative or NaN components count as 0:
    /// radiance is non-negative, so such a value can only be a bug upstream.
    /// Components above [`MAX_SAMPLE_VALUE`] count as it, and luminances
    /// above [`MAX_VARIANCE_LUMINANCE`] as it in Σ luminance², so that no
    /// sum overflows before the sample count would.
    #[inline]
    pub fn add_sample(&mut self, rgb: [f32; 3]) {
        let mut lum = 0.0f64;
        for c in 0..3 {
            let v = rgb[c].clamp(0.0, MAX_SAMPLE_VALUE);
            let v = if v.is_nan() { 0.0 } else { v };
            self.rgb[c] += to_fixed(v);
            lum += LUMINANCE[c] as f64 * v as f64;
        }
        let lum = lum.min(MAX_VARIANCE_LUMINANCE);
        self.lum2 += round_non_negative(lum * lum * SCALE);
        self.count += 1;
    }

    /// [`add_sample`](Self::add_sample) with the four conversions to fixed
    /// point (r, g, b, luminance²) in one AVX register: the same IEEE
    /// operations, so the same sums. Scalar, they were ~8 % of the
    /// Cornell box's packet loop (perf); with them left out it ran 6 %
    /// faster. Values of 2⁵² / 2⁴⁸ = 16 and above (and NaN, ∞) take the
    /// scalar path, where the i64 trick below no longer holds.
    #[cfg(target_arch = "x86_64")]
    #[inline(always)]
    pub(crate) fn add_sample_avx2(&mut self, avx: crate::packet::Avx2, rgb: [f32; 3]) {
        use std::arch::x86_64::*;
        let _ = avx;
        let v = rgb.map(|x| {
            let v = x.clamp(0.0, MAX_SAMPLE_VALUE);
            if v.is_nan() { 0.0 } else { v }
        });
        let lum = ((0.0 + LUMINANCE[0] as f64 * v[0] as f64) + LUMINANCE[1] as f64 * v[1] as f64)
            + LUMINANCE[2] as f64 * v[2] as f64;
        let lum = lum.min(MAX_VARIANCE_LUMINANCE);
        // SAFETY: an `Avx2` token exists only on a CPU with AVX and AVX2.
        let fixed = unsafe {
            let x = _mm256_mul_pd(
                _mm256_setr_pd(v[0] as f64, v[1] as f64, v[2] as f64, lum * lum),
                _mm256_set1_pd(SCALE),
            );
            let two52 = _mm256_set1_pd((1u64 << 52) as f64);
            if _mm256_movemask_pd(_mm256_cmp_pd::<_CMP_LT_OQ>(x, two52)) != 0b1111 {
                return self.add_sample(rgb);
            }
            // `round_non_negative`: truncated, then up where the exact
            // fraction is at least ½; below 2⁵² the result's bits above
            // 2⁵² are the integer itself.
            let t = _mm256_round_pd::<{ _MM_FROUND_TO_ZERO | _MM_FROUND_NO_EXC }>(x);
            let up = _mm256_cmp_pd::<_CMP_GE_OQ>(_mm256_sub_pd(x, t), _mm256_set1_pd(0.5));
            let r = _mm256_add_pd(t, _mm256_and_pd(up, _mm256_set1_pd(1.0)));
            let bits = _mm256_sub_epi64(
                _mm256_castpd_si256(_mm256_add_pd(r, two52)),
                _mm256_castpd_si256(two52),
            );
            let mut fixed = [0i64; 4];
            _mm256_storeu_si256(fixed.as_mut_ptr().cast(), bits);
            fixed
        };
        for (sum, fixed) in self.rgb.iter_mut().zip(fixed) {
            *sum += fixed as i128;
        }
        self.lum2 += fixed[3] as i128;
        self.count += 1;
    }

    #[inline]
    pub fn merge(&mut self, other: &PixelSums) -> Option<()> {
        for c in 0..3 {
            self.rgb[c] = self.rgb[c].checked_add(other.rgb[c])?;
        }
        self.lum2 = self.lum2.checked_add(other.lum2)?;
        self.count = self.count.checked_add(other.count)?;
        Some(())
    }

    /// Mean radiance; black for a pixel with no samples.
    pub fn mean(&self) -> [f32; 3] {
        if self.count == 0 {
            return [0.0; 3];
        }
        let n = self.count as f64;
        self.rgb.map(|s| (from_fixed(s) / n) as f32)
    }

    /// Unbiased sample variance of the luminance of one sample.
    pub fn luminance_variance(&self) -> f64 {
        if self.count < 2 {
            return 0.0;
        }
        let n = self.count as f64;
        let sum: f64 = (0..3)
            .map(|c| LUMINANCE[c] as f64 * from_fixed(self.rgb[c]))
            .sum();
        let var = (from_fixed(self.lum2) - sum * sum / n) / (n - 1.0);
        var.max(0.0)
    }

    /// Standard error of the pixel's mean luminance, σ/√n.
    pub fn standard_error(&self) -> f64 {
        if self.count < 2 {
            return 0.0;
        }
        (self.luminance_variance() / self.count as f64).sqrt()
    }

    /// Mean luminance.
    pub fn mean_luminance(&self) -> f64 {
        let m = self.mean();
        (0..3).map(|c| LUMINANCE[c] as f64 * m[c] as f64).sum()
    }
}

/// Per-pixel sums over a rectangle: one tile of one pass, or a whole image.
/// The single accumulation type of both the local renderer and the farm.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct TileSums {
    rect: TileRect,
    /// Row-major, `rect.width × rect.height`.
    pixels: Vec<PixelSums>,
}

/// Bytes one pixel takes in [`TileSums::encode`]: 4 × i128 + u32.
pub const ENCODED_PIXEL_BYTES: usize = 4 * 16 + 4;

impl TileSums {
    /// All zero.
    pub fn new(rect: TileRect) -> Self {
        Self {
            rect,
            pixels: vec![PixelSums::default(); rect.pixel_count()],
        }
    }

    /// Sums from row-major pixels (e.g. a store's own encoding); the count
    /// must match the rectangle, and sums must be non-negative.
    pub fn from_pixels(rect: TileRect, pixels: Vec<PixelSums>) -> Result<Self, AccumError> {
        if pixels.len() != rect.pixel_count() {
            return Err(AccumError::BufferSize {
                expected: rect.pixel_count() * ENCODED_PIXEL_BYTES,
                got: pixels.len() * ENCODED_PIXEL_BYTES,
                rect,
            });
        }
        if let Some(i) = pixels
            .iter()
            .position(|p| p.rgb.iter().any(|&v| v < 0) || p.lum2 < 0)
        {
            return Err(AccumError::NegativeSum {
                x: rect.x + i as u32 % rect.width,
                y: rect.y + i as u32 / rect.width,
            });
        }
        Ok(Self { rect, pixels })
    }

    pub fn rect(&self) -> TileRect {
        self.rect
    }

    pub fn pixels(&self) -> &[PixelSums] {
        &self.pixels
    }

    /// The pixel at absolute image coordinates.
    pub fn pixel(&self, x: u32, y: u32) -> Option<&PixelSums> {
        if x < self.rect.x
            || y < self.rect.y
            || x >= self.rect.x + self.rect.width
            || y >= self.rect.y + self.rect.height
        {
            return None;
        }
        let i = (y - self.rect.y) as usize * self.rect.width as usize + (x - self.rect.x) as usize;
        self.pixels.get(i)
    }

    /// Adds `other`'s sums into the pixels of `self` it covers. `other` must
    /// lie inside `self` (a tile into an image, or a pass into its tile).
    /// On error nothing is changed.
    pub fn add(&mut self, other: &TileSums) -> Result<(), AccumError> {
        if !self.rect.contains(&other.rect) {
            return Err(AccumError::OutsideImage {
                tile: other.rect,
                image: self.rect,
            });
        }
        // Two passes, no allocation: check that nothing overflows, then add.
        let rows = |this: &Self| {
            let (ox, oy, w) = (other.rect.x, other.rect.y, other.rect.width as usize);
            let start = this.index(ox, oy);
            let stride = this.rect.width as usize;
            (0..other.rect.height as usize).map(move |r| (start + r * stride, r * w, w))
        };
        for (dst, src, w) in rows(self) {
            for (i, (a, b)) in self.pixels[dst..dst + w]
                .iter()
                .zip(&other.pixels[src..src + w])
                .enumerate()
            {
                let mut sum = *a;
                if sum.merge(b).is_none() {
                    return Err(AccumError::Overflow {
                        x: other.rect.x + i as u32,
                        y: other.rect.y + (src / w) as u32,
                    });
                }
            }
        }
        for (dst, src, w) in rows(self) {
            for (a, b) in self.pixels[dst..dst + w]
                .iter_mut()
                .zip(&other.pixels[src..src + w])
            {
                a.merge(b).expect("checked above");
            }
        }
        Ok(())
    }

    fn index(&self, x: u32, y: u32) -> usize {
        (y - self.rect.y) as usize * self.rect.width as usize + (x - self.rect.x) as usize
    }

    /// The sub-rectangle `rect` of these sums.
    pub fn crop(&self, rect: TileRect) -> Result<TileSums, AccumError> {
        if !self.rect.contains(&rect) {
            return Err(AccumError::OutsideImage {
                tile: rect,
                image: self.rect,
            });
        }
        let mut pixels = Vec::with_capacity(rect.pixel_count());
        for y in rect.y..rect.y + rect.height {
            for x in rect.x..rect.x + rect.width {
                pixels.push(self.pixels[self.index(x, y)]);
            }
        }
        Ok(TileSums { rect, pixels })
    }

    /// Checks that every pixel holds exactly `expected` samples (what a
    /// result for one sample range must hold).
    pub fn check_samples(&self, expected: u32) -> Result<(), AccumError> {
        for (i, p) in self.pixels.iter().enumerate() {
            if p.count != expected {
                return Err(AccumError::SampleCount {
                    x: self.rect.x + i as u32 % self.rect.width,
                    y: self.rect.y + i as u32 / self.rect.width,
                    expected,
                    got: p.count,
                });
            }
        }
        Ok(())
    }

    /// Packed little-endian encoding: per pixel `rgb[0..3]`, `lum2` as i128,
    /// then `count` as u32 ([`ENCODED_PIXEL_BYTES`] bytes).
    pub fn encode(&self) -> Vec<u8> {
        let mut out = Vec::with_capacity(self.pixels.len() * ENCODED_PIXEL_BYTES);
        for p in &self.pixels {
            for v in p.rgb {
                out.extend_from_slice(&v.to_le_bytes());
            }
            out.extend_from_slice(&p.lum2.to_le_bytes());
            out.extend_from_slice(&p.count.to_le_bytes());
        }
        out
    }

    /// Inverse of [`encode`](Self::encode). Refuses a buffer of the wrong
    /// size for `rect` and negative sums (radiance is non-negative).
    pub fn decode(rect: TileRect, bytes: &[u8]) -> Result<TileSums, AccumError> {
        let expected = rect.pixel_count() * ENCODED_PIXEL_BYTES;
        if bytes.len() != expected {
            return Err(AccumError::BufferSize {
                expected,
                got: bytes.len(),
                rect,
            });
        }
        let mut pixels = Vec::with_capacity(rect.pixel_count());
        for (i, chunk) in bytes.chunks_exact(ENCODED_PIXEL_BYTES).enumerate() {
            let word =
                |k: usize| i128::from_le_bytes(chunk[16 * k..16 * k + 16].try_into().unwrap());
            let p = PixelSums {
                rgb: [word(0), word(1), word(2)],
                lum2: word(3),
                count: u32::from_le_bytes(chunk[64..68].try_into().unwrap()),
            };
            if p.rgb.iter().any(|&v| v < 0) || p.lum2 < 0 {
                return Err(AccumError::NegativeSum {
                    x: rect.x + i as u32 % rect.width,
                    y: rect.y + i as u32 / rect.width,
                });
            }
            pixels.push(p);
        }
        Ok(TileSums { rect, pixels })
    }

    /// Mean radiance per pixel, row-major RGB.
    pub fn mean_rgb(&self) -> Vec<f32> {
        self.pixels.iter().flat_map(|p| p.mean()).collect()
    }

    /// Minimum sample count over the pixels.
    pub fn min_samples(&self) -> u32 {
        self.pixels.iter().map(|p| p.count).min().unwrap_or(0)
    }

    /// Mean over pixels of the relative standard error of the luminance
    /// (σ/√n / mean), skipping black pixels: the job's noise figure.
    pub fn mean_relative_error(&self) -> f64 {
        let mut sum = 0.0;
        let mut n = 0usize;
        for p in &self.pixels {
            let m = p.mean_luminance();
            if p.count >= 2 && m > 1e-6 {
                sum += p.standard_error() / m;
                n += 1;
            }
        }
        if n == 0 { 0.0 } else { sum / n as f64 }
    }
}

#[cfg(test)]
// Tests may take the platform's maths library (clippy.toml).
#[allow(clippy::disallowed_methods)]
mod tests {
    use super::*;

    #[cfg(target_arch = "x86_64")]
    #[test]
    fn the_avx2_sample_sums_are_the_scalar_sums() {
        let Some(avx) = crate::packet::Avx2::detect() else {
            eprintln!("no AVX2 on this CPU: its renders never call add_sample_avx2");
            return;
        };
        let mut state = 0x853c49e6748fea9bu64;
        let mut next = || {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (state >> 32) as u32
        };
        let special = [
            0.0,
            -0.0,
            -1.0,
            0.5 / (1u64 << 48) as f32,
            15.999999,
            16.0,
            17.5,
            1e9,
            f32::NAN,
            f32::NEG_INFINITY,
            f32::MIN_POSITIVE,
        ];
        let (mut scalar, mut lanes) = (PixelSums::default(), PixelSums::default());
        for i in 0..200_000u32 {
            let rgb: [f32; 3] = std::array::from_fn(|_| match next() % 8 {
                0 => special[next() as usize % special.len()],
                // Any bits below 2³² (larger samples' squares overflow
                // a thousand-sample sum): every sign and most exponents.
                1 => f32::from_bits(next() & 0xcfff_ffff),
                // 24-bit mantissas below 2⁻¹⁶: fixed-point values with every
                // fraction the rounding decides, ½ and its neighbours included.
                2 | 3 => (next() >> 8) as f32 / (1u64 << (40 + next() % 24)) as f32,
                _ => (next() >> 8) as f32 / (1 << 20) as f32,
            });
            scalar.add_sample(rgb);
            lanes.add_sample_avx2(avx, rgb);
            assert_eq!(scalar, lanes, "sample {i}: {rgb:?}");
            if i % 1000 == 0 {
                (scalar, lanes) = (PixelSums::default(), PixelSums::default());
            }
        }
    }

    #[test]
    fn fast_rounding_is_the_library_rounding() {
        let mut cases = vec![0.0, 0.5, 1.5, 2.5, 0.49999999999999994, 4503599627370495.5];
        cases.extend([
            (1u64 << 53) as f64,
            (1u64 << 62) as f64,
            1e20 * SCALE,
            1e40 * SCALE,
        ]);
        let mut bits = 0x3ff0_0000_0000_0000u64;
        for _ in 0..200_000 {
            bits = bits
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            // Non-negative, 2^-10 ≤ x < 2^70, every mantissa.
            let exponent = 1013 + (bits >> 56) % 80;
            let x = f64::from_bits(exponent << 52 | (bits & ((1 << 52) - 1)));
            cases.extend([x, x.floor() + 0.5]);
        }
        for x in cases {
            assert_eq!(round_non_negative(x), x.round() as i128, "{x:e}");
        }
    }

    fn sums_of(
        rect: TileRect,
        range: SampleRange,
        f: impl Fn(u32, u32, u32) -> [f32; 3],
    ) -> TileSums {
        let mut t = TileSums::new(rect);
        for y in rect.y()..rect.y() + rect.height() {
            for x in rect.x()..rect.x() + rect.width() {
                let i = t.index(x, y);
                for s in range.first()..range.end() {
                    t.pixels[i].add_sample(f(x, y, s));
                }
            }
        }
        t
    }

    fn value(x: u32, y: u32, s: u32) -> [f32; 3] {
        let h =
            (x.wrapping_mul(73856093) ^ y.wrapping_mul(19349663) ^ s.wrapping_mul(83492791)) as f32;
        [
            h * 1e-9,
            (h * 1e-7).sin().abs() * 17.0,
            1.0 / (1.0 + s as f32),
        ]
    }

    #[test]
    fn merging_split_ranges_equals_one_range_bit_for_bit() {
        let rect = TileRect::new(3, 5, 7, 4).unwrap();
        let whole = sums_of(rect, SampleRange::new(0, 64).unwrap(), value);
        let mut parts = sums_of(rect, SampleRange::new(0, 16).unwrap(), value);
        parts
            .add(&sums_of(rect, SampleRange::new(16, 16).unwrap(), value))
            .unwrap();
        parts
            .add(&sums_of(rect, SampleRange::new(32, 32).unwrap(), value))
            .unwrap();
        assert_eq!(whole, parts);
    }

    #[test]
    fn encode_decode_round_trips() {
        let rect = TileRect::new(0, 0, 5, 3).unwrap();
        let t = sums_of(rect, SampleRange::new(0, 9).unwrap(), value);
        assert_eq!(TileSums::decode(rect, &t.encode()).unwrap(), t);
    }

    #[test]
    fn decode_refuses_wrong_size_and_negative_sums() {
        let rect = TileRect::new(0, 0, 2, 2).unwrap();
        let t = sums_of(rect, SampleRange::new(0, 2).unwrap(), value);
        let mut bytes = t.encode();
        assert!(matches!(
            TileSums::decode(rect, &bytes[1..]),
            Err(AccumError::BufferSize { .. })
        ));
        bytes[15] = 0x80; // sign bit of the first pixel's red sum
        assert!(matches!(
            TileSums::decode(rect, &bytes),
            Err(AccumError::NegativeSum { x: 0, y: 0 })
        ));
    }

    #[test]
    fn adding_a_tile_outside_the_image_changes_nothing() {
        let image = TileRect::full(4, 4).unwrap();
        let mut sums = TileSums::new(image);
        let outside = TileSums::new(TileRect::new(2, 2, 4, 4).unwrap());
        assert!(sums.add(&outside).is_err());
        assert_eq!(sums, TileSums::new(image));
    }

    #[test]
    fn the_brightest_samples_cannot_overflow_a_pixel_before_its_count_does() {
        let mut pixel = PixelSums::default();
        for huge in [f32::MAX, f32::INFINITY, 1.0e30, MAX_SAMPLE_VALUE] {
            // Each would overflow Σ luminance² at once if it entered squared.
            pixel.add_sample([huge; 3]);
        }
        assert_eq!(pixel.mean(), [MAX_SAMPLE_VALUE; 3]);
        // The largest one sample adds, times the most samples a pixel counts.
        let mut one = PixelSums::default();
        one.add_sample([f32::MAX; 3]);
        let most = u32::MAX as i128;
        assert!(one.rgb.iter().all(|s| s.checked_mul(most).is_some()));
        assert!(one.lum2.checked_mul(most).is_some());
        // Ordinary samples keep their exact luminance² (no clamp applies).
        let mut plain = PixelSums::default();
        plain.add_sample([3.0, 2.0, 1.0]);
        let lum =
            (0.0 + LUMINANCE[0] as f64 * 3.0) + LUMINANCE[1] as f64 * 2.0 + LUMINANCE[2] as f64;
        assert_eq!(plain.lum2, round_non_negative(lum * lum * SCALE));
    }

    #[test]
    fn an_overflowing_add_changes_nothing() {
        let image = TileRect::full(4, 4).unwrap();
        let tile = TileRect::new(1, 2, 2, 2).unwrap();
        let mut sums = sums_of(image, SampleRange::new(0, 2).unwrap(), value);
        let before = sums.clone();
        let mut big = TileSums::new(tile);
        big.pixels[3].rgb[1] = i128::MAX;
        assert_eq!(sums.add(&big), Err(AccumError::Overflow { x: 2, y: 3 }));
        assert_eq!(sums, before);
        // An offset tile lands on exactly its pixels.
        let one = sums_of(tile, SampleRange::new(2, 1).unwrap(), value);
        sums.add(&one).unwrap();
        for y in 0..4 {
            for x in 0..4 {
                let inside = (1..3).contains(&x) && (2..4).contains(&y);
                assert_eq!(sums.pixel(x, y).unwrap().count, if inside { 3 } else { 2 });
            }
        }
    }

    #[test]
    fn tile_grid_covers_the_image_once() {
        let grid = TileGrid::new(100, 37, 16).unwrap();
        let mut covered = vec![0u8; 100 * 37];
        for t in grid.tiles() {
            for y in t.y()..t.y() + t.height() {
                for x in t.x()..t.x() + t.width() {
                    covered[(y * 100 + x) as usize] += 1;
                }
            }
        }
        assert!(covered.iter().all(|&c| c == 1));
    }

    #[test]
    fn pass_grid_clips_the_last_pass() {
        let grid = PassGrid::new(16, 40).unwrap();
        let passes: Vec<_> = grid.passes().map(|r| (r.first(), r.count())).collect();
        assert_eq!(passes, vec![(0, 16), (16, 16), (32, 8)]);
    }

    #[test]
    fn standard_error_of_constant_samples_is_zero() {
        let mut p = PixelSums::default();
        for _ in 0..10 {
            p.add_sample([0.5, 0.5, 0.5]);
        }
        assert!(p.standard_error() < 1e-6);
        assert!((p.mean()[0] - 0.5).abs() < 1e-7);
    }
}
