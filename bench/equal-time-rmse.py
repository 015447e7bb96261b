"""Equal-time image error on cornell-box: ours against Mitsuba 3.

Error is measured against a high-spp render of our own (the two renderers
agree within 0.02 % in the mean, `bench/compare-mitsuba.py`). The error of a
renderer at a given spp does not depend on how loaded the machine is, so it
is measured first, as a curve RMSE(spp) for each; speed is then measured side
by side (alternating, median of each) and the two combine into the error
each renderer reaches in the same wall time:

    RMSE_equal_time = RMSE(spp = samples/s · T / pixels),

interpolated on the measured log-log curve. T is the time Mitsuba needs for
`--budget-spp` samples per pixel at the speed resolution.

    cargo build --release --bin render
    python3 -m pip install mitsuba numpy     # llvm_ad_rgb also needs: apt-get install libllvm19
    python3 bench/equal-time-rmse.py [--res 64] [--ref-spp 32768] [--variant llvm_ad_rgb]
"""
import argparse, json, math, pathlib, statistics, subprocess, sys, tempfile

import mitsuba as mi
import numpy as np

ROOT = pathlib.Path(__file__).resolve().parent.parent
SPEED = ROOT.parent / "shared/bench/mitsuba_speed.py"


def ours(render, res, spp, seed, out, max_depth):
    subprocess.run([render, "--width", str(res), "--height", str(res), "--spp", str(spp), "--seed", str(seed),
                    "--max-depth", str(max_depth), "--out", out], check=True, capture_output=True)
    return np.array(mi.Bitmap(out))[:, :, :3].astype(np.float64)


def rmse(img, ref):
    return float(np.sqrt(np.mean((img - ref) ** 2)))


def interp(curve, spp):
    """log-log interpolation (extrapolation at the ends) of RMSE(spp)."""
    xs = [math.log(s) for s, _ in curve]
    ys = [math.log(e) for _, e in curve]
    x = math.log(spp)
    i = max(1, min(len(xs) - 1, next((k for k, v in enumerate(xs) if v >= x), len(xs) - 1)))
    t = (x - xs[i - 1]) / (xs[i] - xs[i - 1])
    return math.exp(ys[i - 1] + t * (ys[i] - ys[i - 1]))


def slope(curve):
    xs = np.log([s for s, _ in curve])
    ys = np.log([e for _, e in curve])
    return float(np.polyfit(xs, ys, 1)[0])


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--res", type=int, default=64, help="resolution of the error measurement")
    ap.add_argument("--ref-spp", type=int, default=32768)
    ap.add_argument("--spps", default="16,32,64,128,256")
    ap.add_argument("--seeds", type=int, default=8, help="renders per spp and renderer")
    ap.add_argument("--variant", default="llvm_ad_rgb")
    ap.add_argument("--sampler", default="independent", help="Mitsuba's sampler (cornell_box() uses independent)")
    ap.add_argument("--max-depth", type=int, default=8)
    ap.add_argument("--speed-res", type=int, default=512)
    ap.add_argument("--budget-spp", type=int, default=64, help="Mitsuba's spp at --speed-res that sets the time T")
    ap.add_argument("--rounds", type=int, default=2, help="alternating speed measurements of each (0: error curves only)")
    ap.add_argument("--ref", default=str(ROOT / "target/bench/cornell-ref.exr"))
    ap.add_argument("--render", default=str(ROOT / "target/release/render"))
    a = ap.parse_args()
    spps = [int(s) for s in a.spps.split(",")]

    mi.set_variant(a.variant)
    ref_path = pathlib.Path(a.ref)
    if not ref_path.exists():
        ref_path.parent.mkdir(parents=True, exist_ok=True)
        print(f"reference: {a.res}² at {a.ref_spp} spp (cached in {ref_path})", file=sys.stderr)
        ours(a.render, a.res, a.ref_spp, 1000, str(ref_path), a.max_depth)
    ref = np.array(mi.Bitmap(str(ref_path)))[:, :, :3].astype(np.float64)

    def mitsuba_scene(spp):
        # Stratified samplers are set up for their sample count at load time.
        d = mi.cornell_box()
        d["sensor"]["film"].update(width=a.res, height=a.res, rfilter={"type": "box"})
        d["sensor"]["sampler"] = {"type": a.sampler, "sample_count": spp}
        d["integrator"] = {"type": "path", "max_depth": a.max_depth}
        return mi.load_dict(d)

    curve_ours, curve_mi = [], []
    with tempfile.TemporaryDirectory() as tmp:
        for spp in spps:
            scene = mitsuba_scene(spp)
            # RMSE over several seeds (root of the mean squared error): one
            # image's RMSE swings with its few brightest outliers.
            e_o = math.sqrt(statistics.mean(
                rmse(ours(a.render, a.res, spp, s, f"{tmp}/o.exr", a.max_depth), ref) ** 2
                for s in range(a.seeds)))
            e_m = math.sqrt(statistics.mean(
                rmse(np.array(mi.render(scene, spp=spp, seed=100 + s))[:, :, :3].astype(np.float64), ref) ** 2
                for s in range(a.seeds)))
            curve_ours.append((spp, e_o))
            curve_mi.append((spp, e_m))
            print(f"  {spp:5d} spp: RMSE ours {e_o:.5f}, mitsuba {a.variant}/{a.sampler} {e_m:.5f} "
                  f"(ratio {e_m / e_o:.2f})")
    print(f"log-log slope: ours {slope(curve_ours):.3f}, mitsuba {slope(curve_mi):.3f} (1/sqrt(N) is -0.5)")

    if a.rounds == 0:
        return
    # Speed, side by side: alternate the two, take the medians.
    r_o, r_m = [], []
    n = a.speed_res * a.speed_res
    for _ in range(a.rounds):
        out = subprocess.run([a.render, "--width", str(a.speed_res), "--height", str(a.speed_res), "--spp", "64",
                              "--max-depth", str(a.max_depth)], check=True, capture_output=True, text=True).stdout
        r_o.append(float(out.split(" M samples/s")[0].split()[-1]) * 1e6)
        out = subprocess.run([sys.executable, str(SPEED), "--variant", a.variant, "--res", str(a.speed_res),
                              "--spp", "64", "--max-depth", str(a.max_depth)],
                             check=True, capture_output=True, text=True).stdout
        r_m.append(json.loads(out.strip().splitlines()[-1])["samples_per_s"])
    rate_o, rate_m = statistics.median(r_o), statistics.median(r_m)
    t = a.budget_spp * n / rate_m
    spp_o = rate_o * t / n
    e_o, e_m = interp(curve_ours, spp_o), interp(curve_mi, a.budget_spp)
    print(f"speed at {a.speed_res}², 64 spp: ours {rate_o / 1e6:.3f} M samples/s {[round(r / 1e6, 3) for r in r_o]}, "
          f"mitsuba {a.variant} {rate_m / 1e6:.3f} M {[round(r / 1e6, 3) for r in r_m]} (ratio {rate_o / rate_m:.2f})")
    print(f"equal time T = {t:.2f} s ({a.budget_spp} spp of mitsuba at {a.speed_res}²): ours reaches {spp_o:.1f} spp; "
          f"RMSE ours {e_o:.5f} vs mitsuba {e_m:.5f} -> ours/mitsuba = {e_o / e_m:.2f}")


if __name__ == "__main__":
    main()
