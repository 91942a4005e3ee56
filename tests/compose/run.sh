#!/usr/bin/env bash
# The end-to-end fault test over real containers (tests/compose/faults.py): builds the
# images (base image by debootstrap when missing, the binary, the models),
# then brings the stack up, injects faults, asserts, and tears it down.
set -euo pipefail
cd "$(dirname "$0")/../.."
command -v docker-compose >/dev/null || {
  echo "compose-e2e: installing docker-compose" >&2
  DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends docker-compose >/dev/null
}
# The image takes the dev-profile binary (dependencies at opt-level 3), which the test
# run has already built: a release build would add about 20 minutes to CI on 2 cores.
# deploy/build-images.sh alone builds and ships the release binary.
CARGO_BUILD_JOBS=${CARGO_BUILD_JOBS:-2} cargo build --quiet --bin sagenav
SAGENAV_BINARY=${SAGENAV_BINARY:-${CARGO_TARGET_DIR:-target}/debug/sagenav} deploy/build-images.sh --no-build
exec python3 tests/compose/faults.py
