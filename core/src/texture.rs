//! Image textures as the renderer reads them, filtered bilinearly in
//! linear RGB: 8-bit sRGB texels decoded through a table, or linear floats
//! (high-dynamic-range images such as environment maps).
//!
//! 8-bit images stay 8-bit (3 bytes a texel, the image's own precision)
//! rather than expanded to floats: a 4096² texture stays 48 MiB instead of
//! 192 MiB, and the decode is one table read. The table is computed in f64
//! with `libm`, so every CPU decodes to the same bits.

use std::sync::LazyLock;

use glam::{Vec2, Vec3};

/// sRGB-encoded byte → linear value (IEC 61966-2-1's inverse transfer function).
static SRGB_TO_LINEAR: LazyLock<[f32; 256]> = LazyLock::new(|| {
    std::array::from_fn(|i| {
        let c = i as f64 / 255.0;
        let linear = if c <= 0.04045 {
            c / 12.92
        } else {
            libm::pow((c + 0.055) / 1.055, 2.4)
        };
        linear as f32
    })
});

/// The linear value of an sRGB-encoded byte.
pub(crate) fn srgb_to_linear(v: u8) -> f32 {
    SRGB_TO_LINEAR[v as usize]
}

/// Rows from the top of the image, RGB per texel.
enum Texels {
    Srgb8(Vec<u8>),
    Linear(Vec<f32>),
}

pub(crate) struct Texture {
    width: u32,
    height: u32,
    texels: Texels,
}

impl Texture {
    /// `data` holds `width × height` sRGB-encoded RGB triples (validated by
    /// the scene description).
    pub(crate) fn srgb8(width: u32, height: u32, data: Vec<u8>) -> Texture {
        debug_assert_eq!(data.len(), width as usize * height as usize * 3);
        Texture {
            width,
            height,
            texels: Texels::Srgb8(data),
        }
    }

    /// `data` holds `width × height` linear RGB triples.
    pub(crate) fn linear(width: u32, height: u32, data: Vec<f32>) -> Texture {
        debug_assert_eq!(data.len(), width as usize * height as usize * 3);
        Texture {
            width,
            height,
            texels: Texels::Linear(data),
        }
    }

    pub(crate) fn width(&self) -> u32 {
        self.width
    }

    pub(crate) fn height(&self) -> u32 {
        self.height
    }

    /// The linear RGB of texel (x, y), y = 0 the top row.
    pub(crate) fn texel(&self, x: u32, y: u32) -> Vec3 {
        let i = (y as usize * self.width as usize + x as usize) * 3;
        match &self.texels {
            Texels::Srgb8(t) => Vec3::new(
                srgb_to_linear(t[i]),
                srgb_to_linear(t[i + 1]),
                srgb_to_linear(t[i + 2]),
            ),
            Texels::Linear(t) => Vec3::new(t[i], t[i + 1], t[i + 2]),
        }
    }

    /// Linear RGB at texture coordinates `uv` ((0, 0) the image's
    /// bottom-left corner), bilinear between texel centres, repeating.
    #[inline]
    pub(crate) fn lookup(&self, uv: Vec2) -> Vec3 {
        self.bilinear(uv, true)
    }

    /// As [`lookup`](Self::lookup), but clamped at the top and bottom rows
    /// instead of repeating: for latitude–longitude maps, whose rows end at
    /// the poles.
    #[inline]
    pub(crate) fn lookup_clamped_v(&self, uv: Vec2) -> Vec3 {
        self.bilinear(uv, false)
    }

    #[inline]
    fn bilinear(&self, uv: Vec2, repeat_v: bool) -> Vec3 {
        if !uv.is_finite() {
            return self.texel(0, 0);
        }
        let (w, h) = (self.width as f32, self.height as f32);
        // Only the fractional part matters when repeating; reducing first
        // keeps the texel arithmetic exact for any coordinate size.
        let u = uv.x - uv.x.floor();
        let v = if repeat_v {
            uv.y - uv.y.floor()
        } else {
            uv.y.clamp(0.0, 1.0)
        };
        let x = u * w - 0.5;
        let y = (1.0 - v) * h - 0.5;
        let (x0, y0) = (x.floor(), y.floor());
        let (fx, fy) = (x - x0, y - y0);
        let wrap = |i: f32, n: u32| (i as i64).rem_euclid(n as i64) as u32;
        let clamp = |i: f32, n: u32| (i.max(0.0) as u32).min(n - 1);
        let (xa, xb) = (wrap(x0, self.width), wrap(x0 + 1.0, self.width));
        let (ya, yb) = if repeat_v {
            (wrap(y0, self.height), wrap(y0 + 1.0, self.height))
        } else {
            (clamp(y0, self.height), clamp(y0 + 1.0, self.height))
        };
        let top = self.texel(xa, ya) * (1.0 - fx) + self.texel(xb, ya) * fx;
        let bottom = self.texel(xa, yb) * (1.0 - fx) + self.texel(xb, yb) * fx;
        top * (1.0 - fy) + bottom * fy
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// 2×2: top row red, green; bottom row blue, white.
    fn checker() -> Texture {
        Texture::srgb8(2, 2, vec![255, 0, 0, 0, 255, 0, 0, 0, 255, 255, 255, 255])
    }

    #[test]
    fn texel_centres_return_their_texel_with_v_pointing_up() {
        let t = checker();
        assert_eq!(t.lookup(Vec2::new(0.25, 0.75)), Vec3::X, "top-left is red");
        assert_eq!(
            t.lookup(Vec2::new(0.75, 0.75)),
            Vec3::Y,
            "top-right is green"
        );
        assert_eq!(
            t.lookup(Vec2::new(0.25, 0.25)),
            Vec3::Z,
            "bottom-left is blue"
        );
        assert_eq!(t.lookup(Vec2::new(0.75, 0.25)), Vec3::ONE);
    }

    #[test]
    fn lookups_blend_bilinearly_and_repeat() {
        let t = checker();
        let mid = t.lookup(Vec2::new(0.5, 0.5));
        assert!((mid - Vec3::splat(0.5)).abs().max_element() < 1e-6, "{mid}");
        // Whole periods away, the same value (up to the rounding of the shift).
        for uv in [Vec2::new(0.3, 0.6), Vec2::new(0.9, 0.1)] {
            let d = t.lookup(uv) - t.lookup(uv + Vec2::new(3.0, -7.0));
            assert!(d.abs().max_element() < 1e-5, "{uv}: {d}");
        }
        assert!(t.lookup(Vec2::new(f32::NAN, 0.0)).is_finite());
        assert!(t.lookup(Vec2::new(1e30, -1e30)).is_finite());
    }

    #[test]
    fn srgb_decoding_matches_the_standard() {
        assert_eq!(srgb_to_linear(0), 0.0);
        assert_eq!(srgb_to_linear(255), 1.0);
        assert!((srgb_to_linear(188) - 0.5029).abs() < 1e-3);
        assert!((srgb_to_linear(10) - 10.0 / 255.0 / 12.92).abs() < 1e-7);
    }
}
