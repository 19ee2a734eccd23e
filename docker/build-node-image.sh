#!/usr/bin/env bash
# Build a LOCAL image of a Docker Engine node, momarl-node:bookworm, without any container registry: the
# Debian base that build-base-image.sh made (momarl-debian-base:bookworm) plus Debian's docker.io (dockerd,
# containerd, runc) and iptables. The multi-node swarm test (tests/test_multinode.py) runs one privileged
# container of it per swarm node, each a separate engine with its own data root; nothing else uses it.
#
# Idempotent: does nothing if the tag exists (FORCE=1 rebuilds); builds the Debian base first if it is missing.
#
# Environment knobs:
#   FORCE=1              rebuild even if present
#   MOMARL_NODE_TAG      default momarl-node:bookworm
#   MOMARL_BASE_TAG      default momarl-debian-base:bookworm
set -euo pipefail

HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
NODE_TAG="${MOMARL_NODE_TAG:-momarl-node:bookworm}"
BASE_TAG="${MOMARL_BASE_TAG:-momarl-debian-base:bookworm}"
FORCE="${FORCE:-0}"

log() { printf '[build-node-image] %s\n' "$*" >&2; }
die() { printf '[build-node-image] ERROR: %s\n' "$*" >&2; exit 1; }

SECONDS=0
# one build at a time (parallel test runs share the engine)
if command -v flock >/dev/null 2>&1; then
  exec 9>"${TMPDIR:-/tmp}/momarl-build-node-image.lock"
  flock 9 || die "could not lock ${TMPDIR:-/tmp}/momarl-build-node-image.lock"
fi
command -v docker >/dev/null 2>&1 || die "'docker' is not on PATH."
docker info >/dev/null 2>&1 || die "the Docker engine is not reachable ('docker info' failed)."

image_exists() { docker image inspect "$1" >/dev/null 2>&1; }
if [[ "$FORCE" != 1 ]] && image_exists "$NODE_TAG"; then
  log "$NODE_TAG already exists ($(docker image inspect -f '{{.Id}}' "$NODE_TAG" | cut -c1-19)); nothing to do (FORCE=1 to rebuild)."
  exit 0
fi
if ! image_exists "$BASE_TAG"; then
  # build-base-image.sh makes the Debian base on its way to python:3.11-slim; with python:3.11-slim present
  # but the base gone it does nothing, so FORCE it then
  if image_exists python:3.11-slim; then
    die "$BASE_TAG is missing (python:3.11-slim exists): FORCE=1 bash $HERE/build-base-image.sh rebuilds both"
  fi
  bash "$HERE/build-base-image.sh"
  image_exists "$BASE_TAG" || die "$BASE_TAG is still missing after build-base-image.sh"
fi

log "docker build -> $NODE_TAG (FROM $BASE_TAG + Debian's docker.io)"
# Dockerfile on stdin, no build context; legacy builder (no buildx needed). apt reaches the Debian mirror
# from a container (plain http), as in build-base-image.sh.
DOCKER_BUILDKIT=0 docker build -q -t "$NODE_TAG" - >/dev/null <<DOCKERFILE
FROM $BASE_TAG
ENV LANG=C.UTF-8 PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin
RUN set -eux; \\
    apt-get update; \\
    DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends \\
        docker.io iptables iproute2 ca-certificates procps; \\
    rm -rf /var/lib/apt/lists/* /var/cache/apt/archives/*.deb /var/cache/apt/*.bin; \\
    dockerd --version
VOLUME /var/lib/docker
CMD ["dockerd"]
DOCKERFILE
log "done: $NODE_TAG ($(docker image inspect -f '{{.Size}}' "$NODE_TAG" | awk '{printf "%.0f MB", $1/1e6}')) in ${SECONDS} s"
