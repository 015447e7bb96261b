#!/usr/bin/env bash
# Renders the Cornell box on a local farm, through the real REST API:
# starts a coordinator with local gRPC workers on the embedded store (redb),
# then `render --farm` submits the job, follows its progress events and
# downloads the EXR and PNG; the coordinator stops at the end.
#
#   scripts/render-cornell-box.sh            # 256×256, 256 spp, into ./out/
#   SPP=1024 SIZE=512 WORKERS=2 OUT=out scripts/render-cornell-box.sh
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-out}
SPP=${SPP:-256}
SIZE=${SIZE:-256}
WORKERS=${WORKERS:-2}
HTTP_PORT=${HTTP_PORT:-8080}
GRPC_PORT=${GRPC_PORT:-50051}

cargo build --release --bin coordinator --bin render
mkdir -p "$OUT"
./target/release/coordinator --http "127.0.0.1:$HTTP_PORT" --grpc "127.0.0.1:$GRPC_PORT" \
    --data-dir "$OUT/farm-data" --local-workers "$WORKERS" &
coordinator=$!
trap 'kill "$coordinator" 2>/dev/null || true; wait "$coordinator" 2>/dev/null || true' EXIT

# Wait until the REST port accepts connections (bash's /dev/tcp: no curl needed).
for _ in $(seq 1 100); do
    (exec 3<>"/dev/tcp/127.0.0.1/$HTTP_PORT") 2>/dev/null && break
    sleep 0.1
done

./target/release/render --farm "http://127.0.0.1:$HTTP_PORT" --scene cornell-box \
    --width "$SIZE" --height "$SIZE" --spp "$SPP" --max-depth 8 --integrator path --seed 1 \
    --out "$OUT/cornell-box.exr" --png "$OUT/cornell-box.png"
echo "wrote $OUT/cornell-box.exr and $OUT/cornell-box.png"
