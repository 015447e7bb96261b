//! Every BSDF sampler against its own pdf (χ²), eval/pdf consistency of the
//! sample records, reciprocity, and energy conservation.
// Tests may take the platform's maths library (clippy.toml).
#![allow(clippy::disallowed_methods)]

use glam::{Vec2, Vec3};

use super::microfacet::Ggx;
use super::*;
use crate::stats_test::{TestRng, chi2_directions};

const GOLD_ETA: Vec3 = Vec3::new(0.143, 0.374, 1.442);
const GOLD_K: Vec3 = Vec3::new(3.983, 2.385, 1.603);

fn materials() -> Vec<(String, Material)> {
    let mut out = vec![(
        "diffuse".to_string(),
        Material::Diffuse(Diffuse {
            albedo: Vec3::new(0.8, 0.5, 0.2),
        }),
    )];
    for r in [0.4f32, 0.7, 1.0] {
        out.push((
            format!("conductor r={r}"),
            Material::Conductor(Conductor {
                eta: GOLD_ETA,
                k: GOLD_K,
                ggx: Ggx::from_roughness(r),
            }),
        ));
        for eta in [1.5f32, 1.0 / 1.33] {
            out.push((
                format!("dielectric r={r} eta={eta:.3}"),
                Material::Dielectric(Dielectric {
                    eta,
                    ggx: Ggx::from_roughness(r),
                }),
            ));
        }
    }
    out
}

fn dir(theta_deg: f32, phi_deg: f32) -> Vec3 {
    let (t, p) = (theta_deg.to_radians(), phi_deg.to_radians());
    Vec3::new(t.sin() * p.cos(), t.sin() * p.sin(), t.cos())
}

fn outgoing(m: &Material) -> Vec<Vec3> {
    let mut v = vec![dir(10.0, 30.0), dir(60.0, 100.0), dir(85.0, 200.0)];
    if !m.one_sided() {
        v.push(-dir(40.0, 10.0)); // from inside
    }
    v
}

#[test]
fn every_bsdf_sampler_follows_its_pdf() {
    for (name, m) in materials() {
        for wo in outgoing(&m) {
            chi2_directions(
                &format!("{name} wo={wo}"),
                300_000,
                |rng: &mut TestRng| {
                    let uc = rng.next_f32();
                    let u = rng.next2();
                    m.sample(wo, uc, u).map(|s| s.wi)
                },
                |wi| m.pdf(wo, wi),
            );
        }
    }
}

#[test]
fn sample_records_agree_with_eval_and_pdf() {
    for (name, m) in materials() {
        let mut rng = TestRng::new(3);
        for wo in outgoing(&m) {
            for _ in 0..2000 {
                let Some(s) = m.sample(wo, rng.next_f32(), rng.next2()) else {
                    continue;
                };
                let f = m.eval(wo, s.wi);
                let pdf = m.pdf(wo, s.wi);
                let rel = |a: f32, b: f32| (a - b).abs() <= 2e-3 * a.abs().max(b.abs()) + 1e-6;
                assert!(rel(pdf, s.pdf), "{name}: pdf {pdf} vs sampled {}", s.pdf);
                for c in 0..3 {
                    assert!(rel(f[c], s.f[c]), "{name}: f {f} vs sampled {}", s.f);
                }
            }
        }
    }
}

#[test]
fn reflection_is_reciprocal() {
    let mut rng = TestRng::new(11);
    for (name, m) in materials() {
        for _ in 0..500 {
            let a = crate::sampling::cosine_hemisphere(rng.next2());
            let b = crate::sampling::cosine_hemisphere(rng.next2());
            let (fab, fba) = (m.eval(a, b), m.eval(b, a));
            assert!(
                (fab - fba).abs().max_element() <= 1e-4 * fab.max_element().max(1.0),
                "{name}: {fab} vs {fba}"
            );
        }
    }
}

#[test]
fn refraction_obeys_generalised_reciprocity() {
    // For radiance-scaled BTDFs: f(ωo, ωi) · η_i² = f(ωi, ωo) · η_o²
    // (Veach 1997, eq. 5.14), with η the index on each direction's side.
    let mut rng = TestRng::new(12);
    for (name, m) in materials() {
        let Material::Dielectric(d) = m else { continue };
        for _ in 0..500 {
            let wo = crate::sampling::cosine_hemisphere(rng.next2());
            let wi = -crate::sampling::cosine_hemisphere(rng.next2());
            let (eta_o, eta_i) = (1.0, d.eta);
            let a = m.eval(wo, wi).x * eta_i * eta_i;
            let b = m.eval(wi, wo).x * eta_o * eta_o;
            // f32 Fresnel near the critical angle limits the agreement.
            assert!(
                (a - b).abs() <= 2e-2 * a.max(b).max(1e-3),
                "{name}: {a} vs {b}"
            );
        }
    }
}

#[test]
fn no_bsdf_reflects_more_than_it_receives() {
    for (name, m) in materials() {
        for wo in outgoing(&m) {
            let mut rng = TestRng::new(5);
            let n = 100_000;
            let mut sum = Vec3::ZERO;
            for _ in 0..n {
                if let Some(s) = m.sample(wo, rng.next_f32(), rng.next2()) {
                    // Undo the 1/η² radiance scaling: energy, not radiance, is conserved.
                    sum += s.weight() * s.eta * s.eta;
                }
            }
            let albedo = sum / n as f32;
            assert!(
                albedo.max_element() <= 1.01,
                "{name} wo={wo}: albedo {albedo}"
            );
        }
    }
}

#[test]
fn smooth_dielectric_splits_energy_by_fresnel() {
    let glass = Material::Dielectric(Dielectric {
        eta: 1.5,
        ggx: Ggx::from_roughness(0.0),
    });
    let wo = dir(0.0, 0.0);
    let r = glass.sample(wo, 0.0, Vec2::ZERO).unwrap();
    let t = glass.sample(wo, 0.99, Vec2::ZERO).unwrap();
    assert!(r.delta && t.delta);
    assert!(
        (r.pdf - 0.04).abs() < 1e-4,
        "normal-incidence Fresnel of glass is 4 %"
    );
    assert!((r.wi - wo).length() < 1e-6);
    assert!(
        (t.wi + wo).length() < 1e-6,
        "normal incidence refracts straight through"
    );
    assert!(
        (t.weight().x - 1.0 / (1.5 * 1.5)).abs() < 1e-4,
        "radiance scales by 1/η²"
    );
}
