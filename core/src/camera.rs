//! Pinhole and thin-lens cameras, following `shared/scenes/cornell-box.md`:
//! for pixel (px, py) with sub-pixel offset (sx, sy), u = (px+sx)/W,
//! v = (py+sy)/H, t = tan(fov/2), dir = normalize(((2u−1)·t·W/H, (1−2v)·t, −1))
//! in camera space (looking down −z, +y up, +x right). An orthographic
//! camera of view height h instead starts every ray at
//! ((2u−1)·h/2·W/H, (1−2v)·h/2, 0) and sends it down −z.

use glam::{Vec2, Vec3};

#[cfg(target_arch = "x86_64")]
use crate::packet::{Avx2, F8, F8x3};
use crate::sampling::concentric_disk;
use crate::scene::CameraDesc;

#[derive(Clone, Debug)]
pub(crate) struct Camera {
    origin: Vec3,
    /// Camera-to-world basis: right, up, backward (camera looks down −z).
    right: Vec3,
    up: Vec3,
    back: Vec3,
    tan_half_fov: f32,
    /// Half the view height of an orthographic camera; `None`: perspective.
    half_height: Option<f32>,
    aspect: f32,
    width: f32,
    height: f32,
    lens_radius: f32,
    focus_distance: f32,
    /// Clipping distances along the viewing axis (0 and ∞ without clipping).
    near: f32,
    far: f32,
}

impl Camera {
    pub(crate) fn new(desc: &CameraDesc, width: u32, height: u32) -> Camera {
        let origin = Vec3::from(desc.position);
        let target = Vec3::from(desc.look_at);
        let back = (origin - target).normalize();
        let right = Vec3::from(desc.up).cross(back).normalize();
        let up = back.cross(right);
        Camera {
            origin,
            right,
            up,
            back,
            tan_half_fov: libm::tanf(desc.fov_y_degrees.to_radians() * 0.5),
            half_height: desc.orthographic_height.map(|h| h * 0.5),
            aspect: width as f32 / height as f32,
            width: width as f32,
            height: height as f32,
            lens_radius: desc.aperture_radius,
            focus_distance: desc.focus_distance.unwrap_or((target - origin).length()),
            near: desc.clip.map_or(0.0, |c| c[0]),
            far: desc.clip.map_or(f32::INFINITY, |c| c[1]),
        }
    }

    /// Where a pinhole camera's rays start.
    #[cfg(target_arch = "x86_64")]
    #[inline(always)]
    pub(crate) fn origin(&self) -> Vec3 {
        self.origin
    }

    /// Primary ray (origin, unit direction, farthest distance it may hit
    /// at) through `pixel + offset`; `lens` is used only by a thin-lens camera.
    #[inline(always)]
    pub(crate) fn ray(&self, px: u32, py: u32, offset: Vec2, lens: Vec2) -> (Vec3, Vec3, f32) {
        let (org, dir) = self.unclipped_ray(px, py, offset, lens);
        if self.near == 0.0 && self.far == f32::INFINITY {
            return (org, dir, f32::INFINITY);
        }
        // Every ray starts on the lens plane (camera-space z = 0), so the
        // clipping plane at depth z is z / cos θ along it.
        let cos = -dir.dot(self.back);
        let (t_near, t_far) = (self.near / cos, self.far / cos);
        (org + dir * t_near, dir, t_far - t_near)
    }

    /// The directions of [`ray`](Self::ray) for eight samples at once,
    /// one per lane (`px`, `py` the pixels, `ox`, `oy` the sub-pixel
    /// offsets), for a pinhole camera without clipping planes, whose rays
    /// all start at its origin and reach to infinity; `None` for other
    /// cameras. The scalar code's IEEE operations in its order, lane by
    /// lane, so the same bits.
    #[cfg(target_arch = "x86_64")]
    #[inline(always)]
    pub(crate) fn pinhole_directions(
        &self,
        avx: Avx2,
        px: F8,
        py: F8,
        ox: F8,
        oy: F8,
    ) -> Option<F8x3> {
        let pinhole = self.half_height.is_none() && self.lens_radius <= 0.0;
        if !pinhole || self.near != 0.0 || self.far != f32::INFINITY {
            return None;
        }
        let (one, two) = (avx.splat(1.0), avx.splat(2.0));
        let u = (px + ox) / avx.splat(self.width);
        let v = (py + oy) / avx.splat(self.height);
        let tan = avx.splat(self.tan_half_fov);
        let lx = (two * u - one) * tan * avx.splat(self.aspect);
        let ly = (one - two * v) * tan;
        // `to_world((lx, ly, −1))`: right·lx + up·ly + back·(−1), per axis.
        let (r, up, back) = (self.right, self.up, self.back * -1.0);
        let x = avx.splat(r.x) * lx + avx.splat(up.x) * ly + avx.splat(back.x);
        let y = avx.splat(r.y) * lx + avx.splat(up.y) * ly + avx.splat(back.y);
        let z = avx.splat(r.z) * lx + avx.splat(up.z) * ly + avx.splat(back.z);
        // `normalize`: times 1 / √(x² + y² + z²).
        let recip = one / (x * x + y * y + z * z).sqrt();
        Some(F8x3([x * recip, y * recip, z * recip]))
    }

    #[inline(always)]
    fn unclipped_ray(&self, px: u32, py: u32, offset: Vec2, lens: Vec2) -> (Vec3, Vec3) {
        let u = (px as f32 + offset.x) / self.width;
        let v = (py as f32 + offset.y) / self.height;
        if let Some(half) = self.half_height {
            let start = Vec3::new(
                (2.0 * u - 1.0) * half * self.aspect,
                (1.0 - 2.0 * v) * half,
                0.0,
            );
            return (self.origin + self.to_world(start), -self.back);
        }
        let local = Vec3::new(
            (2.0 * u - 1.0) * self.tan_half_fov * self.aspect,
            (1.0 - 2.0 * v) * self.tan_half_fov,
            -1.0,
        );
        if self.lens_radius <= 0.0 {
            let dir = self.to_world(local).normalize();
            return (self.origin, dir);
        }
        // Thin lens: the point at depth `focus_distance` along the pinhole ray
        // stays sharp; the ray starts from a uniform point on the lens disk.
        let focus = local * self.focus_distance;
        let d = concentric_disk(lens) * self.lens_radius;
        let start = Vec3::new(d.x, d.y, 0.0);
        let dir = self.to_world(focus - start).normalize();
        (self.origin + self.right * d.x + self.up * d.y, dir)
    }

    #[inline]
    fn to_world(&self, v: Vec3) -> Vec3 {
        self.right * v.x + self.up * v.y + self.back * v.z
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::CameraDesc;

    #[test]
    fn centre_pixel_looks_at_target_and_red_wall_is_left() {
        let desc = crate::scene::SceneDesc::builtin("cornell-box")
            .unwrap()
            .camera;
        let cam = Camera::new(&desc, 256, 256);
        let (o, d, _) = cam.ray(128, 128, Vec2::ZERO, Vec2::ZERO);
        assert_eq!(o, Vec3::new(0.0, 0.0, 3.9));
        assert!((d - Vec3::new(0.0, 0.0, -1.0)).length() < 1e-6);
        let (_, left, _) = cam.ray(0, 128, Vec2::ZERO, Vec2::ZERO);
        assert!(left.x < 0.0, "column 0 must look towards −x (red wall)");
        let (_, top, _) = cam.ray(128, 0, Vec2::ZERO, Vec2::ZERO);
        assert!(top.y > 0.0, "row 0 must look up");
    }

    #[cfg(target_arch = "x86_64")]
    #[test]
    fn eight_pinhole_lanes_give_the_scalar_rays_bits() {
        use crate::packet::LANES;
        let Some(avx) = crate::packet::tests::avx2_or_say_why_not() else {
            return;
        };
        let mut desc = crate::scene::SceneDesc::builtin("cornell-box")
            .unwrap()
            .camera;
        desc.look_at = [0.3, -0.2, 0.1];
        let cam = Camera::new(&desc, 640, 360);
        let mut state = 0x2545f4914f6cdd1du64;
        let mut next = || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            state
        };
        for _ in 0..2000 {
            let px: [u32; LANES] = std::array::from_fn(|_| (next() % 640) as u32);
            let py: [u32; LANES] = std::array::from_fn(|_| (next() % 360) as u32);
            let off: [[f32; LANES]; 2] = std::array::from_fn(|_| {
                std::array::from_fn(|_| (next() >> 40) as f32 / (1u64 << 24) as f32)
            });
            let [x, y, z] = cam
                .pinhole_directions(
                    avx,
                    avx.load(&px.map(|p| p as f32)),
                    avx.load(&py.map(|p| p as f32)),
                    avx.load(&off[0]),
                    avx.load(&off[1]),
                )
                .expect("a pinhole camera")
                .0;
            let mut lanes = [[0f32; LANES]; 3];
            x.store(&mut lanes[0]);
            y.store(&mut lanes[1]);
            z.store(&mut lanes[2]);
            for l in 0..LANES {
                let (org, dir, tmax) =
                    cam.ray(px[l], py[l], Vec2::new(off[0][l], off[1][l]), Vec2::ZERO);
                assert_eq!(org, cam.origin);
                assert_eq!(tmax, f32::INFINITY);
                let got = Vec3::new(lanes[0][l], lanes[1][l], lanes[2][l]);
                assert_eq!(
                    got.to_array().map(f32::to_bits),
                    dir.to_array().map(f32::to_bits)
                );
            }
        }
        // Cameras whose rays start elsewhere or end earlier are not pinholes here.
        let zero = avx.splat(0.0);
        for change in [
            |d: &mut CameraDesc| d.aperture_radius = 0.1,
            |d: &mut CameraDesc| d.orthographic_height = Some(2.0),
            |d: &mut CameraDesc| d.clip = Some([0.5, 100.0]),
        ] {
            let mut other = desc.clone();
            change(&mut other);
            let cam = Camera::new(&other, 64, 64);
            assert!(
                cam.pinhole_directions(avx, zero, zero, zero, zero)
                    .is_none()
            );
        }
    }

    #[test]
    fn thin_lens_rays_of_one_pixel_meet_on_the_focus_plane() {
        let mut desc = crate::scene::SceneDesc::builtin("cornell-box")
            .unwrap()
            .camera;
        desc.aperture_radius = 0.2;
        desc.focus_distance = Some(2.5);
        let cam = Camera::new(&desc, 64, 64);
        let offset = Vec2::new(0.3, 0.7);
        // Where the pinhole ray of this pixel position crosses the focus plane z = 3.9 − 2.5.
        let (o, d, _) = Camera::new(
            &CameraDesc {
                aperture_radius: 0.0,
                ..desc.clone()
            },
            64,
            64,
        )
        .ray(10, 50, offset, Vec2::ZERO);
        let focus = o + d * (2.5 / -d.z);
        let mut origins = Vec::new();
        for lens in [
            Vec2::new(0.1, 0.2),
            Vec2::new(0.9, 0.5),
            Vec2::new(0.4, 0.95),
        ] {
            let (o, d, _) = cam.ray(10, 50, offset, lens);
            let hit = o + d * ((focus.z - o.z) / d.z);
            assert!((hit - focus).length() < 1e-5, "{hit} vs {focus}");
            assert!(
                (o - Vec3::new(0.0, 0.0, 3.9)).length() <= 0.2 + 1e-6,
                "origin on the lens disk"
            );
            origins.push(o);
        }
        assert!(origins[0] != origins[1], "a lens, not a pinhole");
    }

    #[test]
    fn orthographic_rays_are_parallel_and_tile_the_view_window() {
        let mut desc = crate::scene::SceneDesc::builtin("cornell-box")
            .unwrap()
            .camera;
        desc.orthographic_height = Some(2.0);
        desc.clip = Some([0.5, 3.0]);
        // 2:1, so the window is 4 × 2 scene units around (0, 0, 3.9).
        let cam = Camera::new(&desc, 128, 64);
        for (px, py, offset, corner) in [
            (0, 0, Vec2::ZERO, Vec3::new(-2.0, 1.0, 3.9)),
            (127, 63, Vec2::ONE, Vec3::new(2.0, -1.0, 3.9)),
            (64, 32, Vec2::ZERO, Vec3::new(0.0, 0.0, 3.9)),
        ] {
            let (o, d, tmax) = cam.ray(px, py, offset, Vec2::new(0.3, 0.8));
            assert_eq!(d, -cam.back, "every ray along the view axis");
            assert!((d - Vec3::new(0.0, 0.0, -1.0)).length() < 1e-6, "{d}");
            // Clipping applies along that axis: the ray starts 0.5 in front.
            let start = corner - Vec3::new(0.0, 0.0, 0.5);
            assert!((o - start).length() < 1e-5, "{o} vs {start}");
            assert!((tmax - 2.5).abs() < 1e-5, "{tmax}");
        }
    }

    #[test]
    fn clipped_rays_span_exactly_the_slab_between_the_clipping_planes() {
        let mut desc = crate::scene::SceneDesc::builtin("cornell-box")
            .unwrap()
            .camera;
        desc.clip = Some([1.0, 3.0]);
        let cam = Camera::new(&desc, 64, 64);
        for (px, py) in [(0, 0), (32, 32), (63, 10)] {
            let (o, d, tmax) = cam.ray(px, py, Vec2::splat(0.5), Vec2::ZERO);
            // Depth along the viewing axis (−z from z = 3.9) of both ends.
            let depth = |p: Vec3| 3.9 - p.z;
            assert!((depth(o) - 1.0).abs() < 1e-5, "{o}");
            assert!((depth(o + d * tmax) - 3.0).abs() < 1e-5, "{}", o + d * tmax);
        }
    }
}
