//! Tonemapped previews: exposure (in stops), the sRGB transfer function
//! (IEC 61966-2-1), clamp to [0, 1], 8 bits per channel. Written row by
//! row through the `png` crate's stream writer, a band of rows at a time.

use std::io::Write;

use super::{Bands, OutputError};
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
    let mut out = Vec::new();
    encode_to(sums, exposure, &mut out)?;
    Ok(out)
}

/// Writes the PNG of the image `source` hands out band by band to `out` as
/// it is compressed, holding one band at a time.
pub fn encode_to(source: &dyn Bands, exposure: f32, out: impl Write) -> Result<(), OutputError> {
    let png_error = |e: png::EncodingError| match e {
        png::EncodingError::IoError(e) => OutputError::Sink(e),
        e => OutputError::Png(e.to_string()),
    };
    let (width, height) = source.size();
    let mut encoder = png::Encoder::new(out, width, height);
    encoder.set_color(png::ColorType::Rgb);
    encoder.set_depth(png::BitDepth::Eight);
    encoder.set_compression(png::Compression::Balanced);
    encoder.set_filter(png::Filter::Adaptive);
    let mut writer = encoder.write_header().map_err(png_error)?;
    let mut rows = writer.stream_writer().map_err(png_error)?;
    let mut y = 0;
    while y < height {
        let (first, band) = source.band(y)?;
        let bytes = tonemap(&band, exposure);
        let row_bytes = width as usize * 3;
        let skip = (y - first) as usize * row_bytes;
        rows.write_all(&bytes[skip..]).map_err(OutputError::Sink)?;
        y = first + band.rect().height();
    }
    rows.finish().map_err(png_error)?;
    Ok(())
}

/// Writes [`encode`]'s bytes to `path`.
pub fn write(path: &std::path::Path, sums: &TileSums, exposure: f32) -> Result<(), OutputError> {
    let bytes = encode(sums, exposure)?;
    std::fs::write(path, bytes).map_err(|source| OutputError::Io {
        path: path.display().to_string(),
        source,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::accum::{SampleRange, TileRect};
    use crate::render::render_tile;
    use crate::scene::{Scene, SceneDesc};
    use crate::settings::RenderSettings;

    #[test]
    fn the_streamed_png_holds_the_tonemapped_pixels() {
        let scene = Scene::build(&SceneDesc::builtin("cornell-box").unwrap()).unwrap();
        let (w, h) = (50, 150);
        let sums = render_tile(
            &scene,
            &RenderSettings::new(w, h),
            TileRect::full(w, h).unwrap(),
            SampleRange::new(0, 2).unwrap(),
        );
        let bytes = encode(&sums, 1.0).unwrap();
        let decoded = image::load_from_memory_with_format(&bytes, image::ImageFormat::Png)
            .unwrap()
            .into_rgb8();
        assert_eq!(decoded.dimensions(), (w, h));
        assert_eq!(decoded.into_raw(), tonemap(&sums, 1.0));
    }
}
