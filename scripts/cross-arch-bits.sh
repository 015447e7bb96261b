#!/usr/bin/env bash
# Do an x86-64 and an AArch64 build of the renderer give the same bits?
#
# Builds `render` for aarch64-unknown-linux-gnu (cross gcc as the linker),
# runs it under qemu-user next to the native x86-64 build on the same
# scenes, and compares every pixel value of both EXRs (beauty, variance,
# sample counts) bit for bit. The x86-64 build takes its SIMD copies
# (AVX2 where the CPU has it), the AArch64 one its portable code, so this
# also checks that those agree.
#
# Not part of the test suite: it needs Debian packages and a second
# release build (~7 min on 2 cores). The farm still refuses workers of
# another architecture (`farm_core::RENDERER` names it); this is the
# evidence a decision to allow mixed fleets would need, re-run per release.
#
#   scripts/cross-arch-bits.sh        # prints SAME BITS / DIFFER per image
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-/tmp/cross-arch-bits}
TARGET=aarch64-unknown-linux-gnu

command -v qemu-aarch64 >/dev/null && command -v aarch64-linux-gnu-gcc >/dev/null || {
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq qemu-user gcc-aarch64-linux-gnu libc6-dev-arm64-cross
}
rustup target add "$TARGET"
python3 -c 'import OpenEXR, numpy' 2>/dev/null || pip install -q OpenEXR numpy

cargo build --release -p farm-render
CARGO_TARGET_AARCH64_UNKNOWN_LINUX_GNU_LINKER=aarch64-linux-gnu-gcc \
    cargo build --release -p farm-render --target "$TARGET"

dir=${CARGO_TARGET_DIR:-target}
native=$dir/release/render
arm() { qemu-aarch64 -L /usr/aarch64-linux-gnu "$dir/$TARGET/release/render" "$@"; }
rm -rf "$OUT" && mkdir -p "$OUT/x86_64" "$OUT/aarch64"

# The Cornell box with a glass and a rough gold box, a mirror and a rough
# glass sphere: every BSDF the core has.
$native --scene cornell-box --export-scene "$OUT/cornell.json" --width 8 --height 8 --spp 1 >/dev/null
python3 - "$OUT/cornell.json" "$OUT/materials.json" <<'EOF'
import json, sys
d = json.load(open(sys.argv[1]))
d["materials"].update({
    "glass": {"type": "dielectric", "ior": 1.5},
    "rough-glass": {"type": "dielectric", "ior": 1.5, "roughness": 0.3},
    "gold": {"type": "conductor", "eta": [0.143, 0.374, 1.442], "k": [3.983, 2.385, 1.603], "roughness": 0.4},
    "mirror": {"type": "conductor", "eta": [0.2, 0.9, 1.1], "k": [3.9, 2.4, 2.2]},
})
cubes = [s for s in d["shapes"] if s["type"] == "cube"]
cubes[0]["material"], cubes[1]["material"] = "glass", "gold"
d["shapes"] += [
    {"type": "sphere", "center": [-0.5, 0.3, 0.0], "radius": 0.2, "material": "mirror"},
    {"type": "sphere", "center": [0.4, 0.3, -0.2], "radius": 0.2, "material": "rough-glass"},
]
json.dump(d, open(sys.argv[2], "w"))
EOF
# A 100k-triangle height field: large enough for the interleaved tree walks.
python3 - "$OUT/field.obj" <<'EOF'
import math, sys
n = 224
with open(sys.argv[1], "w") as f:
    for j in range(n + 1):
        for i in range(n + 1):
            x, z = 2 * i / n - 1, 2 * j / n - 1
            f.write(f"v {x:.6f} {0.1 * math.sin(7 * x) * math.cos(5 * z):.6f} {z:.6f}\n")
    for j in range(n):
        for i in range(n):
            a = j * (n + 1) + i + 1
            f.write(f"f {a} {a + n + 1} {a + 1}\nf {a + 1} {a + n + 1} {a + n + 2}\n")
EOF

scenes=(
    "cb --width 64 --height 64 --spp 16"
    "seed --scene cornell-seed --width 48 --height 48 --spp 8"
    "furnace --scene furnace --width 32 --height 32 --spp 8"
    "usd --scene ../shared/scenes/usd/cornell-box.usda --width 48 --height 48 --spp 8"
    "direct --scene cornell-seed --integrator direct --width 32 --height 32 --spp 8"
    "bsdf --scene cornell-seed --integrator path-bsdf --width 32 --height 32 --spp 8"
    "nee --scene cornell-seed --integrator path-nee --width 32 --height 32 --spp 8"
    "area --rect-light-sampling area --width 32 --height 32 --spp 8"
    "tiles --width 40 --height 40 --spp 12 --tile 16 --pass-spp 5"
    "materials --scene $OUT/materials.json --width 48 --height 48 --spp 32"
    "field --scene $OUT/field.obj --width 48 --height 48 --spp 4"
)
for s in "${scenes[@]}"; do
    read -r name args <<<"$s"
    if [ "$name" = usd ] && [ ! -e ../shared/scenes/usd/cornell-box.usda ]; then continue; fi
    # shellcheck disable=SC2086
    $native $args --threads 2 --out "$OUT/x86_64/$name.exr" >/dev/null
    # shellcheck disable=SC2086
    arm $args --threads 2 --out "$OUT/aarch64/$name.exr" >/dev/null
done

python3 - "$OUT/x86_64" "$OUT/aarch64" <<'EOF'
import os, sys
import numpy as np, OpenEXR
a_dir, b_dir = sys.argv[1:]
same_all = True
for name in sorted(os.listdir(a_dir)):
    a, b = OpenEXR.File(os.path.join(a_dir, name)), OpenEXR.File(os.path.join(b_dir, name))
    values, differ = 0, 0
    for pa, pb in zip(a.parts, b.parts, strict=True):
        for ch, data in pa.channels.items():
            x, y = np.asarray(data.pixels), np.asarray(pb.channels[ch].pixels)
            values += x.size
            differ += x.size if x.shape != y.shape else int(np.count_nonzero(x.view(np.uint32) != y.view(np.uint32)))
    print(f"{name}: {'SAME BITS' if differ == 0 else f'DIFFER ({differ} values)'} of {values} values")
    same_all &= differ == 0
print("ALL SAME" if same_all else "SOME DIFFER")
sys.exit(0 if same_all else 1)
EOF
