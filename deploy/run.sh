#!/usr/bin/env bash
# Builds the product and runs it. With no arguments it starts the service
# (`excavator serve`) on the simulated excavator at http://127.0.0.1:8080, history in
# ./excavator.db; on the first start it prints the URL with an operator token. Any
# arguments are passed to `excavator` instead (e.g. `compare --seeds 1-7`).
#
# The build is cargo's dev profile, as the root Cargo.toml sets it up: the controllers
# and the simulator optimised (opt-level 2), the service's runtime at opt-level 1, our
# crates with line tables. A cold build of it is about 40 % of the release build's CPU
# (docs/benchmarks.md), the simulated machine and the dashboard run the same, and the
# test command (deploy/test.sh) reuses its dependencies. A machine's install
# (deploy/install.sh) builds the release profile; EXCAVATOR_PROFILE=release makes this
# script do so too.
set -euo pipefail
cd "$(dirname "$0")/.."
profile=${EXCAVATOR_PROFILE:-dev}
case $profile in
  dev) dir=debug ;;
  release) dir=release ;;
  *) echo "EXCAVATOR_PROFILE must be dev or release, not '$profile'" >&2; exit 2 ;;
esac
cargo build --profile "$profile" --locked -p excavator --bin excavator
if [ "$#" -eq 0 ]; then
  # The dashboard that `serve` serves from web/dist, built from the committed lock file.
  (cd web && npm ci --no-audit --no-fund && npm run build)
  set -- serve --listen 127.0.0.1:8080 --db excavator.db
fi
exec "${CARGO_TARGET_DIR:-target}/$dir/excavator" "$@"
