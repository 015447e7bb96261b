#!/usr/bin/env bash
# Renders the Cornell box on a local farm, through the real REST API:
# starts a coordinator with local gRPC workers on the embedded store (redb),
# submits the job, follows its progress, downloads the EXR and PNG, and stops.
#
#   scripts/render-cornell-box.sh            # 256×256, 256 spp, into ./out/
#   SPP=1024 SIZE=512 WORKERS=2 OUT=out scripts/render-cornell-box.sh
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-out}
SPP=${SPP:-256}
SIZE=${SIZE:-256}
WORKERS=${WORKERS:-2}
HTTP=127.0.0.1:${HTTP_PORT:-8080}
GRPC=127.0.0.1:${GRPC_PORT:-50051}
API=http://$HTTP/api/v1

cargo build --release --bin coordinator
mkdir -p "$OUT"
./target/release/coordinator --http "$HTTP" --grpc "$GRPC" --data-dir "$OUT/farm-data" \
    --local-workers "$WORKERS" &
coordinator=$!
trap 'kill "$coordinator" 2>/dev/null || true; wait "$coordinator" 2>/dev/null || true' EXIT

for _ in $(seq 1 100); do
    curl -sf "http://$HTTP/healthz" >/dev/null && break
    sleep 0.1
done
curl -sf "http://$HTTP/healthz" >/dev/null || { echo "coordinator did not come up on $HTTP" >&2; exit 1; }

job=$(curl -sS -f -X POST "$API/jobs" -H 'content-type: application/json' \
    -d "{\"scene\":\"cornell-box\",\"width\":$SIZE,\"height\":$SIZE,\"spp\":$SPP,\"max_depth\":8,\"integrator\":\"path\",\"seed\":1}")
id=$(printf '%s' "$job" | sed -n 's/.*"id":"\([^"]*\)".*/\1/p')
echo "submitted job $id"

start=$(date +%s)
while :; do
    status=$(curl -sS -f "$API/jobs/$id")
    state=$(printf '%s' "$status" | sed -n 's/.*"state":"\([a-z_]*\)".*/\1/p')
    progress=$(printf '%s' "$status" | sed -n 's/.*"progress":\([0-9.e-]*\).*/\1/p')
    printf '\r%-10s %5.1f %%' "$state" "$(awk "BEGIN{print 100*${progress:-0}}")"
    case "$state" in
        done) break ;;
        failed|cancelled) echo; echo "job $id $state: $status" >&2; exit 1 ;;
    esac
    sleep 0.5
done
echo
curl -sS -f -o "$OUT/cornell-box.exr" "$API/jobs/$id/image.exr"
curl -sS -f -o "$OUT/cornell-box.png" "$API/jobs/$id/image.png"
echo "job $id done in $(( $(date +%s) - start )) s: $OUT/cornell-box.exr, $OUT/cornell-box.png"
curl -sS -f "$API/jobs/$id"; echo
