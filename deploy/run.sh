#!/usr/bin/env bash
# Builds the product in release mode and runs it. With no arguments it runs the
# default job on the simulated excavator; any arguments are passed to `excavator`.
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build --release --locked -p excavator
if [ "$#" -eq 0 ]; then
  set -- compare --seeds 1-7 --passes 7 --plot target/figure-6-4.svg
fi
exec target/release/excavator "$@"
