//! The acceleration structure: an 8-wide compressed BVH (obvhs' CWBVH,
//! Ylitie et al. 2017) over all primitives, with the primitives stored in
//! BVH leaf order so traversal reads them without an index indirection.

use std::time::Duration;

use glam::Vec3;
use obvhs::{BvhBuildParams, cwbvh::CwBvh, ray::Ray, ray::RayHit};

use crate::shape::{Primitive, RayShear, Shape, intersect_sphere, intersect_triangle, to_a};

/// The closest hit of a ray.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Hit {
    pub t: f32,
    /// Index into [`Geometry::primitives`].
    pub prim: u32,
    /// Barycentrics of p1 and p2 (triangles only).
    pub b1: f32,
    pub b2: f32,
}

/// Up to this many primitives, the BVH is built with obvhs' slow preset.
const THOROUGH_BUILD_MAX_PRIMS: usize = 65_536;

pub(crate) struct Geometry {
    bvh: Option<CwBvh>,
    /// In BVH order.
    primitives: Vec<Primitive>,
}

impl Geometry {
    pub(crate) fn build(primitives: Vec<Primitive>) -> Geometry {
        if primitives.is_empty() {
            return Geometry {
                bvh: None,
                primitives,
            };
        }
        let aabbs: Vec<_> = primitives.iter().map(Primitive::aabb).collect();
        // Small scenes build in milliseconds whatever the preset, so they
        // get obvhs' thorough one (wider PLOC search, more reinsertion):
        // −5.8 % instructions per cornell-box sample under callgrind. Large
        // ones keep the preset that builds about as fast as Embree.
        let params = if aabbs.len() <= THOROUGH_BUILD_MAX_PRIMS {
            BvhBuildParams::slow_build()
        } else {
            BvhBuildParams::medium_build()
        };
        let mut bvh = obvhs::cwbvh::builder::build_cwbvh(&aabbs, params, &mut Duration::default());
        let ordered: Vec<Primitive> = bvh
            .primitive_indices
            .iter()
            .map(|&i| primitives[i as usize])
            .collect();
        // Leaves now index `ordered` directly.
        bvh.primitive_indices = (0..ordered.len() as u32).collect();
        Geometry {
            bvh: Some(bvh),
            primitives: ordered,
        }
    }

    pub(crate) fn primitives(&self) -> &[Primitive] {
        &self.primitives
    }

    /// Closest hit along `org + t·dir`, t in (0, tmax). `dir` is unit length.
    #[inline]
    pub(crate) fn intersect(&self, org: Vec3, dir: Vec3, tmax: f32) -> Option<Hit> {
        let bvh = self.bvh.as_ref()?;
        let shear = RayShear::new(org, dir);
        let ray = Ray::new(to_a(org), to_a(dir), 0.0, tmax);
        let mut hit = RayHit::none();
        // A hit the closure reports is always nearer than the current tmax,
        // so obvhs accepts it: the last barycentrics written are the closest's.
        let mut bary = (0.0f32, 0.0f32);
        bvh.ray_traverse(ray, &mut hit, |r, id| {
            let prim = &self.primitives[id];
            match &prim.shape {
                Shape::Triangle(t) => match intersect_triangle(t, &shear, r.tmin, r.tmax) {
                    Some((tt, b1, b2)) => {
                        bary = (b1, b2);
                        tt
                    }
                    None => f32::INFINITY,
                },
                Shape::Sphere(s) => match intersect_sphere(s, org, dir, r.tmin, r.tmax) {
                    Some(tt) => {
                        bary = (0.0, 0.0);
                        tt
                    }
                    None => f32::INFINITY,
                },
            }
        });
        (hit.t < tmax).then_some(Hit {
            t: hit.t,
            prim: hit.primitive_id,
            b1: bary.0,
            b2: bary.1,
        })
    }

    /// Whether anything blocks `org + t·dir` for t in (0, tmax).
    #[inline]
    pub(crate) fn occluded(&self, org: Vec3, dir: Vec3, tmax: f32) -> bool {
        let Some(bvh) = self.bvh.as_ref() else {
            return false;
        };
        let shear = RayShear::new(org, dir);
        let ray = Ray::new(to_a(org), to_a(dir), 0.0, tmax);
        !bvh.ray_traverse_miss(ray, |r, id| match &self.primitives[id].shape {
            Shape::Triangle(t) => {
                intersect_triangle(t, &shear, r.tmin, r.tmax).map_or(f32::INFINITY, |h| h.0)
            }
            Shape::Sphere(s) => {
                intersect_sphere(s, org, dir, r.tmin, r.tmax).unwrap_or(f32::INFINITY)
            }
        })
    }
}
