#!/usr/bin/env bash
# Property-based API testing of a real coordinator against its own served
# OpenAPI document, with schemathesis (PyPI): every operation, positive and
# negative cases, every check (no 5xx, statuses and bodies as documented).
#
#   pip install schemathesis openapi-spec-validator   # once
#   bench/schemathesis.sh                    # 1,000 examples an operation
#   MAX_EXAMPLES=200 bench/schemathesis.sh
#
# The coordinator runs with two tenants' tokens and one local worker, so
# that jobs render, and with its limits at their defaults. Its document is
# first validated with openapi-spec-validator. Exit status: schemathesis's.
set -euo pipefail
cd "$(dirname "$0")/.."
MAX_EXAMPLES=${MAX_EXAMPLES:-1000}
HTTP_PORT=${HTTP_PORT:-18080}
GRPC_PORT=${GRPC_PORT:-18051}
TOKEN=schemathesis-token-0123456789
data=$(mktemp -d)

cargo build --release --bin coordinator
./target/release/coordinator --http "127.0.0.1:$HTTP_PORT" --grpc "127.0.0.1:$GRPC_PORT" \
    --data-dir "$data" --local-workers 1 --local-worker-threads 1 \
    --tokens "alice:$TOKEN,bob:other-token-0123456789" >"$data/coordinator.log" 2>&1 &
coordinator=$!
trap 'kill "$coordinator" 2>/dev/null || true; wait "$coordinator" 2>/dev/null || true; echo "coordinator log: $data/coordinator.log"' EXIT

for _ in $(seq 1 100); do
    (exec 3<>"/dev/tcp/127.0.0.1/$HTTP_PORT") 2>/dev/null && break
    sleep 0.1
done
spec="http://127.0.0.1:$HTTP_PORT/api/v1/openapi.json"

python3 -c "
import json, urllib.request
from openapi_spec_validator import validate
validate(json.load(urllib.request.urlopen('$spec')))
print('openapi-spec-validator: the served document is valid')
"

schemathesis run "$spec" \
    --url "http://127.0.0.1:$HTTP_PORT" \
    --header "Authorization: Bearer $TOKEN" \
    --checks all \
    --max-examples "$MAX_EXAMPLES" \
    --phases examples,coverage,fuzzing \
    --workers 2 \
    --seed 1
if ! kill -0 "$coordinator" 2>/dev/null; then
    echo "the coordinator died during the run" >&2
    exit 1
fi
