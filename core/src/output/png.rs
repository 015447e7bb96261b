//! Tonemapped previews: exposure (in stops), the sRGB transfer function
//! (IEC 61966-2-1), clamp to [0, 1], 8 bits per channel.

use std::io::Cursor;

use super::OutputError;
use crate::accum::TileSums;

#[inline]
fn srgb(linear: f32) -> f32 {
    if linear <= 0.0031308 {
        12.92 * linear
    } else {
        1.055 * libm::powf(linear, 1.0 / 2.4) - 0.055
    }
}

/// 8-bit sRGB bytes of the mean image, row-major RGB.
pub fn tonemap(sums: &TileSums, exposure: f32) -> Vec<u8> {
    let scale = libm::exp2f(exposure);
    sums.mean_rgb()
        .into_iter()
        .map(|v| {
            let v = if v.is_finite() { v * scale } else { 0.0 };
            (srgb(v.clamp(0.0, 1.0)) * 255.0 + 0.5) as u8
        })
        .collect()
}

/// PNG bytes of the tonemapped mean image.
pub fn encode(sums: &TileSums, exposure: f32) -> Result<Vec<u8>, OutputError> {
    let rect = sums.rect();
    let img = image::RgbImage::from_raw(rect.width(), rect.height(), tonemap(sums, exposure))
        .ok_or_else(|| OutputError::Png("buffer size mismatch".into()))?;
    let mut out = Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Png)
        .map_err(|e| OutputError::Png(e.to_string()))?;
    Ok(out.into_inner())
}

/// Writes [`encode`]'s bytes to `path`.
pub fn write(path: &std::path::Path, sums: &TileSums, exposure: f32) -> Result<(), OutputError> {
    let bytes = encode(sums, exposure)?;
    std::fs::write(path, bytes).map_err(|source| OutputError::Io {
        path: path.display().to_string(),
        source,
    })
}
