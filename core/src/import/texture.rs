//! Images referenced by imported materials and lights, decoded into the
//! scene description's texels: 8-bit images (PNG, JPEG) stay 8-bit sRGB,
//! high-dynamic-range ones (OpenEXR, Radiance HDR) become linear floats.
//! Dimensions are checked against the limits from the header, before any
//! pixel is decoded.

use std::io::Cursor;

use super::limits::Limit;
use super::{ImportBudget, ImportError};
use crate::scene::TextureDesc;

/// Decodes the image `file` (`bytes`) into texels, alpha dropped.
pub(crate) fn decode(
    file: &str,
    bytes: &[u8],
    budget: &ImportBudget,
) -> Result<TextureDesc, ImportError> {
    let limits = budget.limits();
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
    let max = limits.max_texture_dimension.min(TextureDesc::MAX_DIMENSION);
    if w > max || h > max {
        return Err(ImportError::Limit {
            file: file.to_string(),
            limit: Limit::TextureDimension,
            message: format!("texture is {w}×{h} pixels, at most {max}×{max} allowed"),
        });
    }
    // Every decode counts, so a texture named by many materials is paid for each time.
    budget.check_time(file)?;
    budget.texels(file, u64::from(w) * u64::from(h))?;
    let image = image::ImageReader::new(Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| malformed(format!("texture: {e}")))?
        .decode()
        .map_err(|e| malformed(format!("texture: {e}")))?;
    if matches!(
        image,
        image::DynamicImage::ImageRgb32F(_) | image::DynamicImage::ImageRgba32F(_)
    ) {
        let image = image.into_rgb32f();
        let (width, height) = image.dimensions();
        let data = image.into_raw();
        if let Some(i) = data.iter().position(|v| !(v.is_finite() && *v >= 0.0)) {
            return Err(malformed(format!(
                "texel {} holds {}; radiance must be finite and ≥ 0",
                i / 3,
                data[i]
            )));
        }
        return Ok(TextureDesc::RgbF32 {
            width,
            height,
            data,
        });
    }
    let image = image.into_rgb8();
    Ok(TextureDesc::Rgb8 {
        width: image.width(),
        height: image.height(),
        data: image.into_raw(),
    })
}

/// Mean linear RGB of decoded texels: what a material whose colour cannot
/// vary over the surface (a conductor's reflectance) takes from a texture.
pub(crate) fn mean_linear_rgb(texture: &TextureDesc) -> [f32; 3] {
    let data = match texture {
        TextureDesc::Rgb8 { data, .. } => data,
        TextureDesc::RgbF32 { data, .. } => {
            let n = (data.len() / 3).max(1) as f64;
            let mut sum = [0f64; 3];
            for p in data.chunks_exact(3) {
                for (s, &v) in sum.iter_mut().zip(p) {
                    *s += v as f64;
                }
            }
            return sum.map(|s| (s / n) as f32);
        }
        TextureDesc::File { .. } => return [1.0; 3],
    };
    let n = (data.len() / 3).max(1) as f64;
    let mut sum = [0f64; 3];
    for p in data.chunks_exact(3) {
        for (s, &v) in sum.iter_mut().zip(p) {
            *s += crate::texture::srgb_to_linear(v) as f64;
        }
    }
    sum.map(|s| (s / n) as f32)
}

#[cfg(test)]
mod tests {
    use super::super::ImportLimits;
    use super::*;

    fn png(w: u32, h: u32, rgb: [u8; 3]) -> Vec<u8> {
        let img = image::RgbImage::from_pixel(w, h, image::Rgb(rgb));
        let mut out = Cursor::new(Vec::new());
        img.write_to(&mut out, image::ImageFormat::Png).unwrap();
        out.into_inner()
    }

    #[test]
    fn a_decoded_texture_keeps_its_texels_and_has_a_mean_linear_colour() {
        let t = decode(
            "t.png",
            &png(4, 2, [255, 188, 0]),
            &ImportBudget::new(&ImportLimits::default()),
        )
        .unwrap();
        let TextureDesc::Rgb8 {
            width,
            height,
            ref data,
        } = t
        else {
            panic!("{t:?}");
        };
        assert_eq!((width, height, data.len()), (4, 2, 24));
        assert_eq!(&data[..3], &[255, 188, 0]);
        let rgb = mean_linear_rgb(&t);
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
        let limits = ImportBudget::new(&limits);
        let err = decode("big.png", &png(9, 1, [0; 3]), &limits).unwrap_err();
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
        assert!(decode("t.png", &truncated, &limits).is_err());
        assert!(decode("t.png", b"not an image", &limits).is_err());
    }

    #[test]
    fn texels_are_summed_over_every_decode_against_max_texels() {
        let budget = ImportBudget::new(&ImportLimits {
            max_texels: 40,
            ..ImportLimits::default()
        });
        let image = png(4, 4, [9; 3]);
        decode("a.png", &image, &budget).unwrap();
        decode("a.png", &image, &budget).unwrap();
        let err = decode("a.png", &image, &budget).unwrap_err();
        assert!(
            matches!(
                err,
                ImportError::Limit {
                    limit: Limit::Texels,
                    ..
                }
            ),
            "{err}"
        );
    }
}
