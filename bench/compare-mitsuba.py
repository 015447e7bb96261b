"""Statistical comparison of our cornell-box with Mitsuba 3's mi.cornell_box().

Renders both at the same settings (box filter, path tracer, max_depth) with two
seeds each and prints, per image region, Mitsuba's seed-to-seed spread, ours, and
the ratio of the two-seed means, plus pixel RMSEs. A real difference shows as a
ratio well outside both spreads.

    cargo build --release --bin render
    python3 -m pip install mitsuba numpy
    python3 bench/compare-mitsuba.py [--res 64] [--spp 2048] [--max-depth 8]
"""
import argparse, pathlib, subprocess, tempfile

import mitsuba as mi
import numpy as np

REGIONS = {  # (row0, row1, col0, col1) as fractions of the image
    "image": (0, 1, 0, 1),
    "ceiling": (1 / 64, 5 / 64, 15 / 64, 25 / 64),
    "back": (15 / 64, 30 / 64, 27 / 64, 37 / 64),
    "floor": (55 / 64, 62 / 64, 20 / 64, 45 / 64),
    "red wall": (20 / 64, 45 / 64, 1 / 64, 6 / 64),
    "green wall": (20 / 64, 45 / 64, 58 / 64, 63 / 64),
}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--res", type=int, default=64)
    ap.add_argument("--spp", type=int, default=2048)
    ap.add_argument("--max-depth", type=int, default=8)
    ap.add_argument("--render", default=str(pathlib.Path(__file__).parent.parent / "target/release/render"))
    a = ap.parse_args()
    mi.set_variant("scalar_rgb")
    d = mi.cornell_box()
    d["sensor"]["film"].update(width=a.res, height=a.res, rfilter={"type": "box"})
    d["integrator"] = {"type": "path", "max_depth": a.max_depth}
    scene = mi.load_dict(d)
    theirs = [np.array(mi.render(scene, spp=a.spp, seed=s))[:, :, :3].astype(np.float64) for s in (11, 12)]
    ours = []
    with tempfile.TemporaryDirectory() as tmp:
        for seed in (0, 1):
            out = f"{tmp}/ours{seed}.exr"
            subprocess.run([a.render, "--width", str(a.res), "--height", str(a.res), "--spp", str(a.spp),
                            "--max-depth", str(a.max_depth), "--seed", str(seed), "--out", out],
                           check=True, capture_output=True)
            ours.append(np.array(mi.Bitmap(out))[:, :, :3].astype(np.float64))
    n = a.res
    for name, (r0, r1, c0, c1) in REGIONS.items():
        sl = (slice(int(r0 * n), int(r1 * n)), slice(int(c0 * n), int(c1 * n)))
        m = lambda img: img[sl].mean(axis=(0, 1))
        spread_m = (m(theirs[0]) / m(theirs[1]) - 1) * 100
        spread_o = (m(ours[0]) / m(ours[1]) - 1) * 100
        ratio = ((m(ours[0]) + m(ours[1])) / (m(theirs[0]) + m(theirs[1])) - 1) * 100
        print(f"{name:10s} mitsuba seed-to-seed {spread_m.round(2)} %  ours seed-to-seed {spread_o.round(2)} %"
              f"  ours/mitsuba {ratio.round(2)} %")
    rmse = lambda x, y: np.sqrt(((x - y) ** 2).mean())
    print(f"pixel RMSE: ours-vs-mitsuba {rmse(ours[0], theirs[0]):.5f}, mitsuba-vs-mitsuba "
          f"{rmse(theirs[0], theirs[1]):.5f}, ours-vs-ours {rmse(ours[0], ours[1]):.5f}")


if __name__ == "__main__":
    main()
