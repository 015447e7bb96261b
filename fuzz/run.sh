#!/usr/bin/env bash
# Builds the fuzz targets and runs one under AFL++ for a time:
#   fuzz/run.sh TARGET SECONDS
# TARGET is one of: load json gltf glb obj usda usdc usdz zip bundle.
# Findings land in fuzz/out/TARGET/default/{crashes,hangs}; fuzz/minimise.sh
# turns one into a regression file. Running it again resumes the campaign.
# The CPU time the campaign used (AFL and the target, user + system) is
# appended to fuzz/out/TARGET/cpu.log when it ends.
#
# Environment: FUZZ_NICE (default 10), FUZZ_TIMEOUT_MS (AFL's hang
# threshold, default 2000), FUZZ_MEMORY_MB (AFL's memory limit, default
# 2048), FUZZ_NO_BUILD=1 to skip the build.
set -euo pipefail

here="$(cd "$(dirname "$0")" && pwd)"
repo="$(dirname "$here")"
target="${1:?usage: fuzz/run.sh TARGET SECONDS}"
seconds="${2:?usage: fuzz/run.sh TARGET SECONDS}"
nice_level="${FUZZ_NICE:-10}"

case "$target" in
  load|bundle) dicts=(usda gltf obj json) ;;
  json) dicts=(json) ;;
  gltf|glb) dicts=(gltf) ;;
  obj) dicts=(obj) ;;
  usda|usdc|usdz) dicts=(usda) ;;
  zip) dicts=(zip) ;;
  *) echo "unknown target $target (load json gltf glb obj usda usdc usdz zip bundle)" >&2; exit 2 ;;
esac

bin="$here/target/release"
if [ "${FUZZ_NO_BUILD:-}" != 1 ]; then
  (cd "$here" && nice -n "$nice_level" cargo afl build --release --bins)
fi
if [ ! -d "$here/seeds/$target" ]; then
  "$bin/make_seeds" "$repo" "$here/seeds"
fi

out="$here/out/$target"
mkdir -p "$out"
dict_args=()
for d in "${dicts[@]}"; do dict_args+=(-x "$here/dict/$d.dict"); done

# Shared cores: no CPU pinning, no frequency checks; we read findings from
# the output directory, not from core dumps. AFL_AUTORESUME continues a
# previous campaign in $out instead of refusing to overwrite it.
export AFL_NO_AFFINITY=1 AFL_SKIP_CPUFREQ=1 AFL_AUTORESUME=1 AFL_NO_UI=1 \
  AFL_I_DONT_CARE_ABOUT_MISSING_CRASHES=1 AFL_SKIP_CRASHES=1
TIMEFORMAT="$(date -u +%FT%TZ) $target ${seconds}s: cpu user %U s sys %S s wall %R s"
{
  time nice -n "$nice_level" cargo afl fuzz -i "$here/seeds/$target" -o "$out" \
    -t "${FUZZ_TIMEOUT_MS:-2000}" -m "${FUZZ_MEMORY_MB:-2048}" -V "$seconds" \
    "${dict_args[@]}" -- "$bin/fuzz_target" "$target" >"$out/afl.log" 2>&1
} 2>>"$out/cpu.log"
tail -n 1 "$out/cpu.log"
"$here/status.sh" "$target"
