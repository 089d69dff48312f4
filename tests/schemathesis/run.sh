#!/usr/bin/env bash
# schemathesis against /openapi.json (issue 6, item 3): starts the built debug server on a free
# loopback port with a temporary database, runs a bounded number of generated requests per
# operation within a time budget, and fails on any 5xx or any response that breaks the document
# (status codes, content types, headers, body schemas). Stops the server on exit.
#
#   cargo build -p rovlab-server && tests/schemathesis/run.sh
#
# SCHEMATHESIS_MAX_EXAMPLES (default 25) and SCHEMATHESIS_MAX_TIME (s, default 90) bound the run.
set -euo pipefail
cd "$(dirname "$0")/../.."

SERVER="${ROVLAB_SERVER_BIN:-$(scripts/target-dir)/debug/rovlab-server}"
[ -x "$SERVER" ] || { echo "build the server first: cargo build -p rovlab-server" >&2; exit 1; }
if ! command -v schemathesis >/dev/null 2>&1; then
  python3 -m pip install --quiet --disable-pip-version-check 'schemathesis>=4.3,<5'
fi

DIR=$(mktemp -d)
PORT=$(python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
# One worker and a short wall-time limit: generated runs that are valid stay cheap.
RUST_LOG=warn "$SERVER" --listen "127.0.0.1:$PORT" --database "$DIR/rovlab.db" --workers 1 \
  --run-timeout-seconds 5 --shutdown-grace-seconds 0 > "$DIR/server.log" 2>&1 &
PID=$!
cleanup() {
  kill "$PID" 2>/dev/null || true
  wait "$PID" 2>/dev/null || true
  rm -rf "$DIR"
}
trap cleanup EXIT

BASE="http://127.0.0.1:$PORT"
for _ in $(seq 1 200); do
  curl -fs "$BASE/readyz" >/dev/null 2>&1 && break
  sleep 0.05
done
curl -fs "$BASE/readyz" >/dev/null

# A done run and a done experiment, so that generated requests also reach the by-id routes with ids
# that exist (half of the time; the other half are generated and mostly 404).
json_field() { python3 -c "import json, sys; print(json.load(sys.stdin)$1)"; }
RUN=$(curl -fs -X POST "$BASE/v1/runs" -H 'content-type: application/json' \
  -d '{"preset": "paper", "controller": "ampc"}' | json_field '["id"]')
EXP=$(curl -fs -X POST "$BASE/v1/experiments" -H 'content-type: application/json' \
  -d '{"preset": "paper"}' | json_field '["id"]')
for _ in $(seq 1 300); do
  curl -fs "$BASE/v1/runs/$RUN" | grep -q '"status":"done"' \
    && curl -fs "$BASE/v1/experiments/$EXP" | grep -q '"status":"done"' && break
  sleep 0.1
done
EXP_RUNS=$(curl -fs "$BASE/v1/experiments/$EXP" | python3 -c \
  'import json, sys; print(",".join(r["id"] for r in json.load(sys.stdin)["runs"]))')
FIRST=${EXP_RUNS%%,*}
cat > "$DIR/schemathesis.toml" <<TOML
[dictionaries.runs]
values = ["$RUN", "$FIRST"]
[dictionaries.experiments]
values = ["$EXP"]
[dictionaries.run_lists]
values = ["$RUN", "$RUN,$FIRST", "$EXP_RUNS"]
[dictionaries.figures]
values = ["displacement.svg", "error.svg", "thrust.svg", "solver.svg", "identification.svg"]

# Every operation with these parameters (compare and figure routes).
[parameters]
"query.runs" = { dictionary = "run_lists", probability = 0.5 }
"path.file" = { dictionary = "figures", probability = 0.5 }

# An id is a run's or an experiment's by its route.
[[operations]]
include-path-regex = "^/v1/runs/[{]id[}]"
parameters = { "path.id" = { dictionary = "runs", probability = 0.5 } }
[[operations]]
include-path-regex = "^/v1/experiments/[{]id[}]"
parameters = { "path.id" = { dictionary = "experiments", probability = 0.5 } }
TOML

STATUS=0
# One schemathesis worker: with two, hypothesis calls ast.parse from two threads at once, and
# CPython 3.11 keeps the AST constructor's recursion counter per interpreter, not per thread, so it
# intermittently raises "SystemError: AST constructor recursion depth mismatch" (cpython gh-106905).
timeout --signal=INT --kill-after=20 "$(( ${SCHEMATHESIS_MAX_TIME:-90} + 60 ))" \
  schemathesis --config-file "$DIR/schemathesis.toml" run "$BASE/openapi.json" \
    --checks not_a_server_error,status_code_conformance,content_type_conformance,response_headers_conformance,response_schema_conformance \
    --max-examples "${SCHEMATHESIS_MAX_EXAMPLES:-25}" \
    --max-time "${SCHEMATHESIS_MAX_TIME:-90}" \
    --request-timeout 30 \
    --seed 6 \
    --workers 1 \
    --no-color \
    --suppress-health-check all \
    --generation-database none \
  || STATUS=$?
if grep -qiE "panicked|internal error" "$DIR/server.log"; then
  echo "the server logged a panic or an internal error:" >&2
  grep -iE "panicked|internal error" "$DIR/server.log" | head -20 >&2
  STATUS=1
fi
exit "$STATUS"
