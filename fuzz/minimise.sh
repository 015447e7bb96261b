#!/usr/bin/env bash
# Turns an AFL finding into a regression file:
#   fuzz/minimise.sh TARGET FINDING NAME
# minimises FINDING (a file under fuzz/out/TARGET/default/crashes or
# hangs) with afl-tmin, keeping whatever makes it crash or hang, writes the
# bytes `import::load` receives for it to fuzz/regressions/NAME, and shows
# what loading it does (with a backtrace). Add a test for NAME to
# core/tests/fuzz_regressions.rs.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
target="${1:?usage: fuzz/minimise.sh TARGET FINDING NAME}"
finding="${2:?usage: fuzz/minimise.sh TARGET FINDING NAME}"
name="${3:?usage: fuzz/minimise.sh TARGET FINDING NAME}"
bin="$here/target/release"
min="$(mktemp)"
trap 'rm -f "$min"' EXIT
mode=()
case "$finding" in */hangs/*) mode=(-H) ;; esac
AFL_NO_AFFINITY=1 nice -n "${FUZZ_NICE:-10}" cargo afl tmin "${mode[@]}" -i "$finding" -o "$min" \
  -t "${FUZZ_TIMEOUT_MS:-2000}" -m "${FUZZ_MEMORY_MB:-2048}" -- "$bin/fuzz_target" "$target" >/dev/null 2>&1 \
  || cp "$finding" "$min"   # tmin refuses findings it cannot reproduce: keep the original
mkdir -p "$here/regressions"
"$bin/reproduce" "$target" --materialise "$min" "$here/regressions/$name"
echo "fuzz/regressions/$name: $(wc -c <"$here/regressions/$name") bytes (from $(wc -c <"$finding"))"
RUST_BACKTRACE=1 timeout 60 "$bin/reproduce" load "$here/regressions/$name" || echo "exit status $?"
