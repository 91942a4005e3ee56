#!/usr/bin/env bash
# The end-to-end fault test over real containers (tests/compose/faults.py): builds the
# images (base image by debootstrap when missing, the release binary), fetches the
# models, then brings the stack up, injects faults, asserts, and tears it down.
set -euo pipefail
cd "$(dirname "$0")/../.."
command -v docker-compose >/dev/null || {
  echo "compose-e2e: installing docker-compose" >&2
  DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends docker-compose >/dev/null
}
deploy/build-images.sh
target/release/sagenav models fetch
exec python3 tests/compose/faults.py
