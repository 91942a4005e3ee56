#!/usr/bin/env bash
# Builds the SageNav images on a machine whose Docker engine cannot pull:
#   1. sagenav-base:bookworm — a minimal Debian bookworm made by debootstrap and
#      `docker import`ed, once (the host's release, so the host-built binary's glibc matches);
#   2. sagenav:latest — that base plus the host-built release `sagenav` binary and the
#      shipped policy checkpoints (deploy/Dockerfile); the episode lists are in the binary.
# Models (MiniLM, the Gemma GGUF) are not baked in: they are fetched into the host's
# cache (`sagenav models fetch`, idempotent), which compose mounts read-only.
#
# Usage: deploy/build-images.sh [--no-build]   (--no-build: reuse the built binary)
# SAGENAV_BINARY=path picks another host-built binary (with --no-build), e.g. a debug one.
set -euo pipefail
cd "$(dirname "$0")/.."

BASE=sagenav-base:bookworm
IMAGE=${SAGENAV_IMAGE:-sagenav:latest}
MIRROR=${DEBIAN_MIRROR:-http://deb.debian.org/debian}
build=1
[[ "${1:-}" == "--no-build" ]] && build=0

log() { echo "build-images: $*" >&2; }

if ! docker image inspect "$BASE" >/dev/null 2>&1; then
  command -v debootstrap >/dev/null || {
    log "installing debootstrap"
    DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends debootstrap >/dev/null \
      || { apt-get update >/dev/null && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends debootstrap >/dev/null; }
  }
  root=$(mktemp -d /tmp/sagenav-rootfs.XXXXXX)
  trap 'rm -rf "$root"' EXIT
  log "debootstrap bookworm (minbase) into $root — a few minutes, once"
  debootstrap --variant=minbase --include=ca-certificates bookworm "$root" "$MIRROR" >/tmp/sagenav-debootstrap.log 2>&1 \
    || { tail -20 /tmp/sagenav-debootstrap.log >&2; exit 1; }
  # Keep the image small: no apt lists, docs or caches.
  rm -rf "$root"/var/lib/apt/lists/* "$root"/var/cache/apt/* "$root"/usr/share/doc/* "$root"/usr/share/man/* "$root"/usr/share/locale/*
  tar -C "$root" -c . | docker import - "$BASE" >/dev/null
  log "imported $BASE"
fi

if [[ $build == 1 ]]; then
  log "cargo build --release --bin sagenav"
  CARGO_BUILD_JOBS=${CARGO_BUILD_JOBS:-2} cargo build --release --quiet --bin sagenav
fi
BIN=${SAGENAV_BINARY:-${CARGO_TARGET_DIR:-target}/release/sagenav}
[[ -x $BIN ]] || { log "$BIN is missing (run without --no-build)"; exit 1; }

log "models fetch"
"$BIN" models fetch >/dev/null

# A small build context: the binary and the shipped checkpoints.
ctx=$(mktemp -d /tmp/sagenav-ctx.XXXXXX)
trap 'rm -rf "$ctx" ${root:-}' EXIT
cp "$BIN" "$ctx"/sagenav
cp deploy/Dockerfile "$ctx"/
mkdir -p "$ctx"/models && cp -r models/policy "$ctx"/models/policy
docker build --quiet -t "$IMAGE" --build-arg BASE="$BASE" --label "org.opencontainers.image.revision=$(git rev-parse --short HEAD 2>/dev/null || echo unknown)" "$ctx" >/dev/null
log "built $IMAGE ($(docker image inspect -f '{{.Size}}' "$IMAGE" | awk '{printf "%.0f MB", $1/1e6}'))"
