//! Goodness-of-fit machinery for the sampler tests (test builds only): a
//! Pearson χ² test of sampled directions against the density the sampler
//! claims, on an equal-area (cos θ, φ) grid — the approach of Mitsuba's
//! `chi2.py` and pbrt-v3's `bsdfs` test.
// Tests may take the platform's maths library (clippy.toml).
#![allow(clippy::disallowed_methods)]

use std::f64::consts::PI;

use glam::{Vec2, Vec3};

/// SplitMix64, a test-only source of independent uniforms.
pub(crate) struct TestRng(u64);

impl TestRng {
    pub(crate) fn new(seed: u64) -> Self {
        TestRng(seed)
    }
    pub(crate) fn next_f32(&mut self) -> f32 {
        self.0 = self.0.wrapping_add(0x9e3779b97f4a7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58476d1ce4e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d049bb133111eb);
        z ^= z >> 31;
        (z >> 40) as f32 / (1u64 << 24) as f32
    }
    pub(crate) fn next2(&mut self) -> Vec2 {
        Vec2::new(self.next_f32(), self.next_f32())
    }
}

/// ln Γ(x), Lanczos approximation (Numerical Recipes §6.1).
fn ln_gamma(x: f64) -> f64 {
    let c = [
        76.18009172947146,
        -86.50532032941677,
        24.01409824083091,
        -1.231739572450155,
        0.1208650973866179e-2,
        -0.5395239384953e-5,
    ];
    let mut y = x;
    let tmp = x + 5.5;
    let tmp = tmp - (x + 0.5) * tmp.ln();
    let mut ser = 1.000000000190015;
    for ci in c {
        y += 1.0;
        ser += ci / y;
    }
    -tmp + (2.5066282746310005 * ser / x).ln()
}

/// Regularised upper incomplete gamma Q(a, x) (Numerical Recipes §6.2).
fn gamma_q(a: f64, x: f64) -> f64 {
    if x <= 0.0 {
        return 1.0;
    }
    if x < a + 1.0 {
        let mut sum = 1.0 / a;
        let mut del = sum;
        let mut ap = a;
        for _ in 0..1000 {
            ap += 1.0;
            del *= x / ap;
            sum += del;
            if del.abs() < sum.abs() * 1e-14 {
                break;
            }
        }
        1.0 - sum * (-x + a * x.ln() - ln_gamma(a)).exp()
    } else {
        let mut b = x + 1.0 - a;
        let mut c = 1.0 / 1e-300;
        let mut d = 1.0 / b;
        let mut h = d;
        for i in 1..1000 {
            let an = -(i as f64) * (i as f64 - a);
            b += 2.0;
            d = an * d + b;
            if d.abs() < 1e-300 {
                d = 1e-300;
            }
            c = b + an / c;
            if c.abs() < 1e-300 {
                c = 1e-300;
            }
            d = 1.0 / d;
            let del = d * c;
            h *= del;
            if (del - 1.0).abs() < 1e-14 {
                break;
            }
        }
        (-x + a * x.ln() - ln_gamma(a)).exp() * h
    }
}

const COS_BINS: usize = 16;
const PHI_BINS: usize = 32;
const SUB: usize = 24;

fn bin_of(w: Vec3) -> usize {
    let c = ((w.z as f64 + 1.0) * 0.5 * COS_BINS as f64).clamp(0.0, COS_BINS as f64 - 1.0) as usize;
    let mut phi = (w.y as f64).atan2(w.x as f64);
    if phi < 0.0 {
        phi += 2.0 * PI;
    }
    let p = (phi / (2.0 * PI) * PHI_BINS as f64).clamp(0.0, PHI_BINS as f64 - 1.0) as usize;
    c * PHI_BINS + p
}

/// Asserts that `sample` draws directions with density `pdf`; `None`
/// samples are failures the pdf must not account for. Returns the p-value.
pub(crate) fn chi2_directions(
    name: &str,
    samples: usize,
    mut sample: impl FnMut(&mut TestRng) -> Option<Vec3>,
    pdf: impl Fn(Vec3) -> f32,
) -> f64 {
    let mut rng = TestRng::new(0x5eed ^ name.len() as u64);
    let mut observed = vec![0f64; COS_BINS * PHI_BINS];
    for _ in 0..samples {
        if let Some(w) = sample(&mut rng) {
            assert!(
                w.is_finite() && (w.length() - 1.0).abs() < 1e-3,
                "{name}: bad direction {w}"
            );
            observed[bin_of(w)] += 1.0;
        }
    }
    // Expected counts: midpoint rule on a SUB×SUB grid in (θ, φ) inside each
    // bin, solid-angle element sin θ dθ dφ. Stepping in θ rather than cos θ
    // resolves lobes that peak at the poles (e.g. near-normal refraction).
    let dc = 2.0 / COS_BINS as f64;
    let dp = 2.0 * PI / PHI_BINS as f64;
    let mut expected = vec![0f64; COS_BINS * PHI_BINS];
    for ci in 0..COS_BINS {
        for pi in 0..PHI_BINS {
            let theta_hi = (-1.0 + dc * ci as f64).clamp(-1.0, 1.0).acos();
            let theta_lo = (-1.0 + dc * (ci + 1) as f64).clamp(-1.0, 1.0).acos();
            let integrate = |sub: usize| {
                let dt = (theta_hi - theta_lo) / sub as f64;
                let (mut acc, mut zeros) = (0.0, 0usize);
                for a in 0..sub {
                    for b in 0..sub {
                        let theta = theta_lo + dt * (a as f64 + 0.5);
                        let phi = dp * (pi as f64 + (b as f64 + 0.5) / sub as f64);
                        let (sin, cos) = theta.sin_cos();
                        let w = Vec3::new(
                            (sin * phi.cos()) as f32,
                            (sin * phi.sin()) as f32,
                            cos as f32,
                        );
                        let v = pdf(w) as f64;
                        zeros += (v == 0.0) as usize;
                        acc += v * sin * dt * dp / sub as f64;
                    }
                }
                (acc, zeros)
            };
            let (mut acc, zeros) = integrate(SUB);
            if zeros > 0 && (zeros < SUB * SUB || observed[ci * PHI_BINS + pi] > 0.0) {
                // The density jumps inside this cell (an emitter's edge, a
                // lobe's cut-off) or hides between grid points: the midpoint
                // rule needs a much finer grid.
                acc = integrate(SUB * 32).0;
            }
            expected[ci * PHI_BINS + pi] = acc * samples as f64;
        }
    }
    // Pool bins with small expectations (χ² needs ≥ 5 per cell).
    let mut order: Vec<usize> = (0..expected.len()).collect();
    order.sort_by(|&a, &b| expected[a].total_cmp(&expected[b]));
    let (mut chi2, mut dof) = (0.0, 0usize);
    let (mut pool_o, mut pool_e) = (0.0, 0.0);
    for i in order {
        if expected[i] == 0.0 {
            assert!(
                observed[i] == 0.0,
                "{name}: {} samples in a bin of zero density",
                observed[i]
            );
            continue;
        }
        if expected[i] < 5.0 {
            pool_o += observed[i];
            pool_e += expected[i];
            if pool_e >= 5.0 {
                chi2 += (pool_o - pool_e) * (pool_o - pool_e) / pool_e;
                dof += 1;
                pool_o = 0.0;
                pool_e = 0.0;
            }
            continue;
        }
        chi2 += (observed[i] - expected[i]).powi(2) / expected[i];
        dof += 1;
    }
    if pool_e > 0.0 {
        chi2 += (pool_o - pool_e) * (pool_o - pool_e) / pool_e;
        dof += 1;
    }
    let p = gamma_q((dof.max(2) - 1) as f64 / 2.0, chi2 / 2.0);
    let mut worst: Vec<(f64, usize)> = (0..expected.len())
        .filter(|&i| expected[i] >= 5.0)
        .map(|i| ((observed[i] - expected[i]).powi(2) / expected[i], i))
        .collect();
    worst.sort_by(|a, b| b.0.total_cmp(&a.0));
    let worst: Vec<String> = worst
        .iter()
        .take(4)
        .map(|&(_, i)| {
            format!(
                "cos∈bin {} φ∈bin {}: observed {} expected {:.1}",
                i / PHI_BINS,
                i % PHI_BINS,
                observed[i],
                expected[i]
            )
        })
        .collect();
    // Significance 1 %, Šidák-corrected for the ~50 χ² tests of the suite.
    let alpha = 1.0 - (1.0f64 - 0.01).powf(1.0 / 50.0);
    assert!(
        p > alpha,
        "{name}: χ² = {chi2:.1} over {dof} cells, p = {p:.2e} < {alpha:.1e}: the sampler does not follow its pdf; worst cells: {worst:?}"
    );
    p
}

#[test]
fn chi2_rejects_a_sampler_that_lies_about_its_pdf() {
    // Uniform-sphere samples against a cosine pdf must fail.
    let result = std::panic::catch_unwind(|| {
        chi2_directions(
            "liar",
            100_000,
            |rng| Some(crate::sampling::uniform_sphere(rng.next2())),
            |w| w.z.max(0.0) / std::f32::consts::PI,
        )
    });
    assert!(result.is_err());
}

#[test]
fn chi2_accepts_uniform_sphere_sampling() {
    chi2_directions(
        "uniform",
        100_000,
        |rng| Some(crate::sampling::uniform_sphere(rng.next2())),
        |_| 1.0 / (4.0 * std::f32::consts::PI),
    );
}
