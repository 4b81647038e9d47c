#!/usr/bin/env bash
# The whole test suite, exactly as CI runs it (.ci/run calls this script).
#
# Installs what the tests need when it is missing, then runs the gates: format, lints, the
# architecture invariants, every test, the fault-injection harnesses at CI size, the fuzz
# targets' build and a benchmark smoke run.
# Safe to run again and again: each install step is skipped when already done.
set -euo pipefail
cd "$(dirname "$0")/.."

step() { printf '\n==> %s\n' "$*"; }

step "toolchain"
cargo --version
rustc --version

step "services the tests use (moto S3+SQS, Mosquitto) on 127.0.0.1: install and start if missing"
bash infra/services.sh start

step "python tools: the IFC oracle (ifcopenshell) and the benchmark peers (scipy, Open3D)"
bash infra/python-tools.sh

step "format"
cargo fmt --all -- --check

step "lints"
cargo clippy --workspace --all-targets --locked -- -D warnings

step "architecture invariants"
bash infra/check-deps.sh

step "tests"
# The tests run the binaries that this very build makes (target/debug/eds, eds-cloud,
# eds-verify, eds-linksim) instead of building them again from inside a test with another
# feature resolution (minutes of AWS SDK rebuilt in CI).
cargo test --workspace --locked --no-run
bin_dir="$(cargo metadata --format-version 1 --no-deps --locked |
  python3 -c 'import json, sys; print(json.load(sys.stdin)["target_directory"])')/debug"
EDS_BIN_DIR="$bin_dir" cargo test --workspace --locked

step "second, independent verifier (Python, written from docs/formats.md) on the golden vectors"
python3 -c 'import blake3' 2>/dev/null || python3 -m pip install --quiet blake3
python3 tools/pyverify/run_vectors.py

step "fault injection at CI size (tools/faults; the full runs and their figures: docs/reliability.md)"
python3 tools/faults/edge.py all --quick --bin-dir "$bin_dir"
# broker-restart is left to its shipped command: a SIGKILLed Mosquitto can lose flags it had
# acknowledged (PUBACK) and not yet persisted (docs/reliability.md).
for campaign in s3-faults replica-kill race sqs-throttle replay rollback; do
  python3 tools/faults/cloud.py "$campaign" --quick --bin-dir "$bin_dir"
done
python3 tools/faults/load.py --quick --bin-dir "$bin_dir"

step "fuzz targets build"
cargo build --manifest-path fuzz/Cargo.toml --locked --bins

step "benchmark smoke run"
"$bin_dir/eds" bench ledger --records 500

step "all gates passed"
