//! The packed encoding of [`TileSums`]: what the store keeps and what
//! workers send. Per pixel one byte `w`, the width in bytes of its largest
//! sum, then its four sums (R, G, B, luminance²) as `w` little-endian bytes
//! each, then the sample count as a little-endian u32.
//!
//! The sums are non-negative i128 fixed-point values far from full: a
//! 32-sample pass of the Cornell box fits in 5–6 bytes a sum, so a pixel
//! takes about 29 bytes instead of [`ENCODED_PIXEL_BYTES`] (68). The
//! encoding is canonical (the width is the smallest that holds the
//! pixel's sums), so equal sums pack to equal bytes.

use super::{AccumError, ENCODED_PIXEL_BYTES, PixelSums, TileRect, TileSums};

/// Bytes of one pixel's width byte and count.
const PIXEL_OVERHEAD: usize = 1 + 4;

impl TileSums {
    /// Appends the packed encoding of these sums to `out`.
    pub fn pack_into(&self, out: &mut Vec<u8>) {
        out.reserve(self.pixels.len() * (PIXEL_OVERHEAD + 4 * 8));
        for p in &self.pixels {
            let words = [p.rgb[0], p.rgb[1], p.rgb[2], p.lum2];
            let widest = words.iter().fold(0u128, |m, &v| m | v as u128);
            let w = 16 - (widest.leading_zeros() / 8) as usize;
            out.push(w as u8);
            for v in words {
                out.extend_from_slice(&v.to_le_bytes()[..w]);
            }
            out.extend_from_slice(&p.count.to_le_bytes());
        }
    }

    /// The packed encoding of these sums.
    pub fn pack(&self) -> Vec<u8> {
        let mut out = Vec::new();
        self.pack_into(&mut out);
        out
    }

    /// Inverse of [`pack`](Self::pack) for the sums of `rect`. Refuses
    /// bytes that hold more or fewer pixels than `rect` (it reads at most
    /// `rect`'s pixels, whatever the buffer's length), a width over 16
    /// and negative sums.
    pub fn unpack(rect: TileRect, mut bytes: &[u8]) -> Result<TileSums, AccumError> {
        let pixel_count = rect.pixel_count();
        let wrong_size = |got: usize| AccumError::PackedSize {
            rect,
            pixels: pixel_count,
            got,
        };
        let mut pixels = Vec::with_capacity(pixel_count);
        while let Some((&w, rest)) = bytes.split_first() {
            let w = w as usize;
            if pixels.len() == pixel_count {
                return Err(wrong_size(pixels.len() + 1));
            }
            let at = pixels.len() as u32;
            if w > 16 {
                return Err(AccumError::PackedWidth {
                    x: rect.x() + at % rect.width(),
                    y: rect.y() + at / rect.width(),
                    width: w,
                });
            }
            if rest.len() < 4 * w + 4 {
                return Err(wrong_size(pixels.len()));
            }
            let word = |k: usize| {
                let mut word = [0u8; 16];
                word[..w].copy_from_slice(&rest[k * w..(k + 1) * w]);
                i128::from_le_bytes(word)
            };
            pixels.push(PixelSums {
                rgb: [word(0), word(1), word(2)],
                lum2: word(3),
                count: u32::from_le_bytes(rest[4 * w..4 * w + 4].try_into().expect("4 bytes")),
            });
            bytes = &rest[4 * w + 4..];
        }
        if pixels.len() != pixel_count {
            return Err(wrong_size(pixels.len()));
        }
        TileSums::from_pixels(rect, pixels)
    }
}

/// The most bytes [`TileSums::pack`] gives for `pixels` pixels: the
/// fixed encoding's size plus a width byte a pixel.
pub fn max_packed_bytes(pixels: usize) -> usize {
    pixels * (ENCODED_PIXEL_BYTES + 1)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample_sums(rect: TileRect) -> TileSums {
        let mut bytes = Vec::new();
        for i in 0..rect.pixel_count() as i128 {
            for v in [i << 47, 3, 0, (i * i) << 40] {
                bytes.extend_from_slice(&v.to_le_bytes());
            }
            bytes.extend_from_slice(&(i as u32 * 7).to_le_bytes());
        }
        TileSums::decode(rect, &bytes).unwrap()
    }

    #[test]
    fn packing_round_trips_in_well_under_half_the_fixed_size() {
        let rect = TileRect::new(3, 4, 9, 5).unwrap();
        let sums = sample_sums(rect);
        let packed = sums.pack();
        assert!(packed.len() < sums.encode().len() / 2, "{}", packed.len());
        assert!(packed.len() <= max_packed_bytes(rect.pixel_count()));
        assert_eq!(TileSums::unpack(rect, &packed).unwrap(), sums);
    }

    #[test]
    fn equal_sums_pack_to_equal_bytes() {
        let rect = TileRect::new(0, 0, 4, 4).unwrap();
        assert_eq!(sample_sums(rect).pack(), sample_sums(rect).pack());
        // The zero pixel takes its width byte and count only.
        assert_eq!(TileSums::new(rect).pack().len(), 16 * PIXEL_OVERHEAD);
    }

    #[test]
    fn a_buffer_of_another_tile_is_refused() {
        let rect = TileRect::new(0, 0, 9, 5).unwrap();
        let packed = sample_sums(rect).pack();
        let smaller = TileRect::new(0, 0, 9, 4).unwrap();
        let larger = TileRect::new(0, 0, 9, 6).unwrap();
        for (r, got) in [(smaller, 37), (larger, 45)] {
            let e = TileSums::unpack(r, &packed).unwrap_err();
            assert_eq!(
                e,
                AccumError::PackedSize {
                    rect: r,
                    pixels: r.pixel_count(),
                    got
                },
                "{e}"
            );
        }
        let e = TileSums::unpack(rect, &packed[..packed.len() - 1]).unwrap_err();
        assert!(matches!(e, AccumError::PackedSize { got: 44, .. }), "{e}");
    }

    #[test]
    fn a_width_over_sixteen_and_a_negative_sum_are_refused() {
        let rect = TileRect::new(10, 20, 2, 1).unwrap();
        let mut packed = TileSums::new(rect).pack();
        packed[5] = 17;
        assert_eq!(
            TileSums::unpack(rect, &packed).unwrap_err(),
            AccumError::PackedWidth {
                x: 11,
                y: 20,
                width: 17
            }
        );
        let mut negative = vec![16u8];
        negative.extend_from_slice(&(-1i128).to_le_bytes());
        negative.extend_from_slice(&[0; 3 * 16 + 4]);
        negative.extend_from_slice(&TileSums::new(TileRect::new(0, 0, 1, 1).unwrap()).pack());
        assert_eq!(
            TileSums::unpack(rect, &negative).unwrap_err(),
            AccumError::NegativeSum { x: 10, y: 20 }
        );
    }
}
