#!/usr/bin/env bash
# Runs every check of the project: formatting, lints, and the whole test suite.
# This is the README's test command; .ci/run calls it on a fresh clone.
set -euo pipefail
cd "$(dirname "$0")/.."

echo "==> test tools: can-utils (log2long), cantools"
if ! command -v log2long >/dev/null 2>&1; then
  if command -v apt-get >/dev/null 2>&1; then
    (apt-get update -qq && apt-get install -y -qq can-utils) || echo "warning: could not install can-utils; the log2long test will be skipped"
  fi
fi
python3 -c 'import cantools' 2>/dev/null || pip install --quiet cantools 2>/dev/null || echo "note: cantools not installed; the DBC vector regeneration test will be skipped"

echo "==> cargo fmt --check"
cargo fmt --all --check

echo "==> cargo clippy --all-targets -- -D warnings"
cargo clippy --workspace --all-targets --locked -- -D warnings

echo "==> cargo test"
cargo test --workspace --locked

echo "==> all checks passed"
