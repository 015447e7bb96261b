//! Textures referenced by imported materials. The core has no UVs yet, so a
//! texture stands for its mean colour: decoded (PNG), sRGB-decoded to
//! linear, averaged. Dimensions are checked against the limits from the
//! header, before any pixel is decoded.

use std::io::Cursor;

use super::ImportError;
use super::limits::{ImportLimits, Limit};

/// Mean linear RGB of the image `file` (`bytes`), alpha ignored.
pub(crate) fn mean_linear_rgb(
    file: &str,
    bytes: &[u8],
    limits: &ImportLimits,
) -> Result<[f32; 3], ImportError> {
    let malformed = |message: String| ImportError::Malformed {
        file: file.to_string(),
        message,
    };
    let reader = image::ImageReader::new(Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| malformed(format!("texture: {e}")))?;
    let (w, h) = reader
        .into_dimensions()
        .map_err(|e| malformed(format!("texture header: {e}")))?;
    let max = limits.max_texture_dimension;
    if w > max || h > max {
        return Err(ImportError::Limit {
            file: file.to_string(),
            limit: Limit::TextureDimension,
            message: format!("texture is {w}×{h} pixels, at most {max}×{max} allowed"),
        });
    }
    let image = image::ImageReader::new(Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| malformed(format!("texture: {e}")))?
        .decode()
        .map_err(|e| malformed(format!("texture: {e}")))?
        .into_rgb8();
    let n = (image.width() as u64 * image.height() as u64).max(1) as f64;
    let mut sum = [0f64; 3];
    for p in image.pixels() {
        for (s, &v) in sum.iter_mut().zip(&p.0) {
            *s += srgb_to_linear(v) as f64;
        }
    }
    Ok(sum.map(|s| (s / n) as f32))
}

/// The sRGB transfer function's inverse (IEC 61966-2-1).
fn srgb_to_linear(v: u8) -> f32 {
    let c = v as f32 / 255.0;
    if c <= 0.04045 {
        c / 12.92
    } else {
        ((c + 0.055) / 1.055).powf(2.4)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn png(w: u32, h: u32, rgb: [u8; 3]) -> Vec<u8> {
        let img = image::RgbImage::from_pixel(w, h, image::Rgb(rgb));
        let mut out = Cursor::new(Vec::new());
        img.write_to(&mut out, image::ImageFormat::Png).unwrap();
        out.into_inner()
    }

    #[test]
    fn a_texture_stands_for_its_mean_linear_colour() {
        let rgb =
            mean_linear_rgb("t.png", &png(4, 2, [255, 188, 0]), &ImportLimits::default()).unwrap();
        assert!((rgb[0] - 1.0).abs() < 1e-6);
        assert!(
            (rgb[1] - 0.5029).abs() < 1e-3,
            "sRGB 188 is linear ≈ 0.503: {rgb:?}"
        );
        assert_eq!(rgb[2], 0.0);
    }

    #[test]
    fn oversized_and_broken_textures_are_refused() {
        let limits = ImportLimits {
            max_texture_dimension: 8,
            ..ImportLimits::default()
        };
        let err = mean_linear_rgb("big.png", &png(9, 1, [0; 3]), &limits).unwrap_err();
        assert!(
            matches!(
                err,
                ImportError::Limit {
                    limit: Limit::TextureDimension,
                    ..
                }
            ),
            "{err}"
        );
        let mut truncated = png(4, 4, [9; 3]);
        truncated.truncate(truncated.len() / 2);
        assert!(mean_linear_rgb("t.png", &truncated, &limits).is_err());
        assert!(mean_linear_rgb("t.png", b"not an image", &limits).is_err());
    }
}
