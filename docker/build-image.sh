#!/usr/bin/env bash
# Build momarl:latest from the top-level Dockerfile.
#
#   1. make sure python:3.11-slim exists (locally built by build-base-image.sh when
#      there is no registry; an image already present is used as is)
#   2. prepare a wheelhouse in ./wheels with the host's pip (the host reaches PyPI;
#      containers here may not), so `docker build` installs offline
#   3. docker build -t momarl:latest .
#
# Environment knobs:
#   MOMARL_IMAGE_TAG=momarl:latest
#   MOMARL_DEPS_TAG=momarl-build:deps   tag kept on the dependency stage (layer cache)
#   MOMARL_WHEEL_TAG=momarl-build:wheel tag kept on the project-wheel stage (layer cache)
#   MOMARL_WHEELHOUSE=1      0: skip the wheelhouse (and remove ./wheels) so the build uses PyPI
#   MOMARL_SKIP_BASE=0       1: do not run build-base-image.sh
#   PIP=...                  host pip command (default: python3 -m pip)
set -euo pipefail

HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
ROOT="$(cd "$HERE/.." && pwd)"
TAG="${MOMARL_IMAGE_TAG:-momarl:latest}"
DEPS_TAG="${MOMARL_DEPS_TAG:-momarl-build:deps}"
WHEEL_TAG="${MOMARL_WHEEL_TAG:-momarl-build:wheel}"
WHEELHOUSE="${MOMARL_WHEELHOUSE:-1}"
PIP="${PIP:-python3 -m pip}"

log() { printf '[build-image] %s\n' "$*" >&2; }
die() { printf '[build-image] ERROR: %s\n' "$*" >&2; exit 1; }

SECONDS=0
# one build at a time (parallel test runs share the engine and ./wheels)
if command -v flock >/dev/null 2>&1; then
  exec 9>"${TMPDIR:-/tmp}/momarl-build-image.lock"
  flock 9 || die "could not lock ${TMPDIR:-/tmp}/momarl-build-image.lock"
fi
command -v docker >/dev/null 2>&1 || die "'docker' is not on PATH."
docker info >/dev/null 2>&1 || die "the Docker engine is not reachable ('docker info' failed)."

if [[ "${MOMARL_SKIP_BASE:-0}" != 1 ]]; then
  bash "$HERE/build-base-image.sh"
fi
docker image inspect python:3.11-slim >/dev/null 2>&1 \
  || die "python:3.11-slim is missing (docker pull python:3.11-slim, or run docker/build-base-image.sh)."

cd "$ROOT"
if [[ "$WHEELHOUSE" == 1 ]]; then
  t0=$SECONDS
  command -v python3 >/dev/null 2>&1 || die "python3 is needed on the host to build the wheelhouse."
  python3 - <<'PY' || die "the host python3 must be 3.11 so the wheels match the image's python"
import sys; sys.exit(sys.version_info[:2] != (3, 11))
PY
  # runtime dependencies + the build backend (pip needs it for `pip install .` offline)
  mapfile -t REQS < <(python3 -c '
import tomllib
d = tomllib.load(open("pyproject.toml", "rb"))
print("\n".join(d["build-system"]["requires"] + d["project"]["dependencies"]))')
  mkdir -p wheels
  printf '*\n' > wheels/.gitignore        # the wheelhouse ignores itself in git
  log "wheelhouse: $PIP wheel -w wheels ${REQS[*]}"
  # ./wheels alone first (no network, ~2 s when it is complete); else PyPI + ./wheels (a host-only
  # PIP_FIND_LINKS dir is not consulted). `rm -rf wheels` picks up newer releases.
  PIP_FIND_LINKS='' $PIP wheel --quiet --no-index --wheel-dir wheels --find-links wheels "${REQS[@]}" \
      >/dev/null 2>&1 \
    || PIP_FIND_LINKS='' $PIP wheel --quiet --wheel-dir wheels --find-links wheels "${REQS[@]}"
  log "wheelhouse ready in $((SECONDS - t0)) s: $(find wheels -name '*.whl' | wc -l) wheels, $(du -sh wheels | cut -f1)"
else
  rm -rf wheels
  log "no wheelhouse: the build installs from PyPI"
fi

t0=$SECONDS
OLD_ID="$(docker image inspect -f '{{.Id}}' "$TAG" 2>/dev/null || true)"
# Legacy builder by default (this engine has no buildx); DOCKER_BUILDKIT=1 works too where buildx exists.
export DOCKER_BUILDKIT="${DOCKER_BUILDKIT:-0}"
# The dependency stage gets a tag so that its layers (the slow part) survive the prune below.
log "docker build --target deps -t $DEPS_TAG $ROOT"
docker build --force-rm -q --target deps -t "$DEPS_TAG" "$ROOT" >/dev/null
# The wheel stage gets a tag too, so that an unchanged source tree is a cache hit next time (untagged, it
# would be pruned below and the project's wheel rebuilt - and the last layers with it - on every run).
log "docker build --target build -t $WHEEL_TAG $ROOT"
docker build --force-rm -q --target build -t "$WHEEL_TAG" "$ROOT" >/dev/null
log "docker build -t $TAG $ROOT"
docker build --force-rm -t "$TAG" "$ROOT"
NEW_ID="$(docker image inspect -f '{{.Id}}' "$TAG")"
if [[ -n "$OLD_ID" && "$OLD_ID" != "$NEW_ID" ]]; then
  # the previous $TAG is now untagged; drop it (its layers shared with the new one stay).
  # Build-stage images are kept: they are the layer cache for the next build.
  docker rmi "$OLD_ID" >/dev/null 2>&1 || true
fi
# untagged build-stage images (a copy of the context each, ~100 MB with the wheelhouse)
if [[ "$DOCKER_BUILDKIT" == 0 ]]; then
  docker image prune -f --filter label=org.momarl.stage=build >/dev/null 2>&1 || true
fi
log "image built in $((SECONDS - t0)) s; $TAG is $(docker image inspect -f '{{.Size}}' "$TAG" | awk '{printf "%.0f MB", $1/1e6}'); total ${SECONDS} s"
