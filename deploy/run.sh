#!/usr/bin/env bash
# Builds the product in release mode and runs it. With no arguments it starts the
# service (`excavator serve`) on the simulated excavator at http://127.0.0.1:8080,
# history in ./excavator.db; on the first start it prints the URL with an operator
# token. Any arguments are passed to `excavator` instead (e.g. `compare --seeds 1-7`).
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build --release --locked -p excavator
if [ "$#" -eq 0 ]; then
  # The dashboard that `serve` serves from web/dist, built from the committed lock file.
  (cd web && npm ci --no-audit --no-fund && npm run build)
  set -- serve --listen 127.0.0.1:8080 --db excavator.db
fi
exec target/release/excavator "$@"
