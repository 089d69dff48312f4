#!/usr/bin/env bash
# The load test in CI size (issue 6, item 2): 64 clients for LOAD_SECONDS (default 10) against
# the built debug server with --max-queue 16. Fails on any 5xx, lost run, or 429 without
# Retry-After (see server/examples/load.rs). The 60 s release figures in docs/RELIABILITY.md:
#   cargo build --release -p rovlab-server --bin rovlab-server --example load
#   "$(scripts/target-dir)"/release/examples/load --seconds 60 --server "$(scripts/target-dir)"/release/rovlab-server
set -euo pipefail
cd "$(dirname "$0")/../.."
TARGET=$(scripts/target-dir)
cargo build -p rovlab-server --bin rovlab-server --example load --example wal_load
timeout --kill-after=10 300 "$TARGET/debug/examples/load" --seconds "${LOAD_SECONDS:-10}" \
  --server "$TARGET/debug/rovlab-server"

# The database stays its size (issue 14): 8 clients write full paper-PID traces and read them back
# for WAL_SECONDS (default 60); fails if the -wal file ever passes 64 MB (see server/examples/wal_load.rs).
timeout --kill-after=10 300 "$TARGET/debug/examples/wal_load" --seconds "${WAL_SECONDS:-60}" \
  --max-wal-mb 64 --min-runs 30 --server "$TARGET/debug/rovlab-server"
