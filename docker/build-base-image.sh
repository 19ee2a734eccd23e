#!/usr/bin/env bash
# Build a LOCAL image tagged python:3.11-slim without any container registry.
#
#   1. debootstrap a minimal Debian bookworm rootfs from the mirror apt already uses
#   2. `docker import` it as momarl-debian-base:bookworm
#   3. build python:3.11-slim FROM that base: Debian's python3 (3.11), a venv at
#      /usr/local so python, python3, python3.11, pip, pip3 live in /usr/local/bin
#      like in the official image.
#
# Idempotent: does nothing if python:3.11-slim already exists (FORCE=1 rebuilds),
# and re-uses momarl-debian-base if only that exists.
#
# Environment knobs:
#   FORCE=1                 rebuild both images even if present
#   MOMARL_DEBIAN_MIRROR    mirror URL (default: first bookworm URI found in /etc/apt/sources.list*)
#   MOMARL_DEBIAN_SUITE     default bookworm (must ship python3.11)
#   MOMARL_PYTHON_TAG       default python:3.11-slim
#   MOMARL_BASE_TAG         default momarl-debian-base:bookworm
#   MOMARL_ROOTFS_DIR       where to debootstrap (default: a mktemp dir, removed afterwards)
set -euo pipefail

SUITE="${MOMARL_DEBIAN_SUITE:-bookworm}"
PY_TAG="${MOMARL_PYTHON_TAG:-python:3.11-slim}"
BASE_TAG="${MOMARL_BASE_TAG:-momarl-debian-base:bookworm}"
FORCE="${FORCE:-0}"

log() { printf '[build-base-image] %s\n' "$*" >&2; }
die() { printf '[build-base-image] ERROR: %s\n' "$*" >&2; exit 1; }

SECONDS=0
# one build at a time (parallel test runs share the engine and ./wheels)
if command -v flock >/dev/null 2>&1; then
  exec 9>"${TMPDIR:-/tmp}/momarl-build-base-image.lock"
  flock 9 || die "could not lock ${TMPDIR:-/tmp}/momarl-build-base-image.lock"
fi

# ---- prerequisites ---------------------------------------------------------
command -v docker >/dev/null 2>&1 \
  || die "'docker' is not on PATH. Install Docker Engine (Debian: apt-get install docker.io) and retry."
docker info >/dev/null 2>&1 \
  || die "the Docker engine is not reachable ('docker info' failed). Start dockerd or check DOCKER_HOST / permissions."

image_exists() { docker image inspect "$1" >/dev/null 2>&1; }

if [[ "$FORCE" != 1 ]] && image_exists "$PY_TAG"; then
  log "$PY_TAG already exists ($(docker image inspect -f '{{.Id}}' "$PY_TAG" | cut -c1-19)); nothing to do (FORCE=1 to rebuild)."
  exit 0
fi

# ---- find the Debian mirror apt already uses --------------------------------
detect_mirror() {  # $1 = suite name
  local f suite="$1"
  # deb822 *.sources: take URIs of the first stanza whose Suites has "$SUITE" exactly.
  for f in /etc/apt/sources.list.d/*.sources; do
    [[ -r "$f" ]] || continue
    awk -v suite="$suite" '
      function flush() { if (uri != "" && ok) { print uri; found=1; exit } uri=""; ok=0 }
      /^[[:space:]]*$/ { flush(); next }
      /^[[:space:]]*#/ { next }
      tolower($1) == "uris:"   { uri=$2 }
      tolower($1) == "suites:" { for (i=2;i<=NF;i++) if ($i==suite) ok=1 }
      END { if (!found) flush() }' "$f"
  done
  # one-line format: deb [opts] URI SUITE COMPONENTS...
  for f in /etc/apt/sources.list /etc/apt/sources.list.d/*.list; do
    [[ -r "$f" ]] || continue
    sed -E 's/\[[^]]*\]//' "$f" | awk -v suite="$suite" '$1=="deb" && $3==suite {print $2}'
  done
}

MIRROR="${MOMARL_DEBIAN_MIRROR:-$(detect_mirror "$SUITE" | head -n1 || true)}"
[[ -n "$MIRROR" ]] || die "no '$SUITE' mirror found in /etc/apt/sources.list*; set MOMARL_DEBIAN_MIRROR=<url>."
MIRROR="${MIRROR%/}"
log "Debian mirror: $MIRROR (suite $SUITE)"

# ---- 1+2: debootstrap + docker import ----------------------------------------
if [[ "$FORCE" == 1 ]] || ! image_exists "$BASE_TAG"; then
  if ! command -v debootstrap >/dev/null 2>&1 && [[ ! -x /usr/sbin/debootstrap ]]; then
    if [[ "$(id -u)" == 0 ]] && command -v apt-get >/dev/null 2>&1; then
      log "debootstrap missing: installing it with apt-get"
      apt-get update -qq
      DEBIAN_FRONTEND=noninteractive apt-get install -y -qq debootstrap >/dev/null
    else
      die "'debootstrap' is not installed. Run as root: apt-get install debootstrap (or run this script as root)."
    fi
  fi
  DEBOOTSTRAP="$(command -v debootstrap || echo /usr/sbin/debootstrap)"
  [[ "$(id -u)" == 0 ]] || die "debootstrap needs root (mknod/chroot); re-run this script as root (e.g. sudo)."

  if [[ -n "${MOMARL_ROOTFS_DIR:-}" ]]; then
    ROOTFS="$MOMARL_ROOTFS_DIR"; KEEP_ROOTFS=1
    rm -rf "$ROOTFS"; mkdir -p "$ROOTFS"
  else
    ROOTFS="$(mktemp -d /tmp/momarl-rootfs.XXXXXX)"; KEEP_ROOTFS=0
  fi
  cleanup() {
    # make sure nothing debootstrap mounted is left behind before removing the dir
    local m
    for m in proc sys dev/pts; do
      if mountpoint -q "$ROOTFS/$m" 2>/dev/null; then umount -l "$ROOTFS/$m" || true; fi
    done
    [[ "$KEEP_ROOTFS" == 1 ]] || rm -rf --one-file-system "$ROOTFS"
  }
  trap cleanup EXIT

  t0=$SECONDS
  log "debootstrap --variant=minbase $SUITE -> $ROOTFS"
  "$DEBOOTSTRAP" --variant=minbase --components=main "$SUITE" "$ROOTFS" "$MIRROR" \
    > "$ROOTFS.debootstrap.log" 2>&1 \
    || { tail -n 30 "$ROOTFS.debootstrap.log" >&2; die "debootstrap failed (full log: $ROOTFS.debootstrap.log)"; }
  rm -f "$ROOTFS.debootstrap.log"
  log "debootstrap done in $((SECONDS - t0)) s"

  # apt sources inside the image: the same mirror, plus -updates (and -security if apt has one).
  {
    echo "deb $MIRROR $SUITE main"
    echo "deb $MIRROR $SUITE-updates main"
  } > "$ROOTFS/etc/apt/sources.list"
  SEC_MIRROR="$(detect_mirror "$SUITE-security" | head -n1 || true)"
  if [[ -n "$SEC_MIRROR" ]]; then
    echo "deb ${SEC_MIRROR%/} $SUITE-security main" >> "$ROOTFS/etc/apt/sources.list"
  fi

  # slim like the official image: no docs/man pages/locales, no apt caches, no recommends.
  cat > "$ROOTFS/etc/dpkg/dpkg.cfg.d/01-momarl-slim" <<'CFG'
path-exclude /usr/share/doc/*
path-include /usr/share/doc/*/copyright
path-exclude /usr/share/man/*
path-exclude /usr/share/info/*
path-exclude /usr/share/locale/*
path-include /usr/share/locale/locale.alias
path-exclude /usr/share/lintian/*
CFG
  cat > "$ROOTFS/etc/apt/apt.conf.d/01-momarl-slim" <<'CFG'
APT::Install-Recommends "false";
APT::Install-Suggests "false";
Acquire::Languages "none";
CFG
  # like Debian's official docker images: apt drops its caches after every run
  cat > "$ROOTFS/etc/apt/apt.conf.d/docker-clean" <<'CFG'
DPkg::Post-Invoke { "rm -f /var/cache/apt/archives/*.deb /var/cache/apt/archives/partial/*.deb /var/cache/apt/*.bin || true"; };
APT::Update::Post-Invoke { "rm -f /var/cache/apt/archives/*.deb /var/cache/apt/archives/partial/*.deb /var/cache/apt/*.bin || true"; };
Dir::Cache::pkgcache "";
Dir::Cache::srcpkgcache "";
CFG
  # what debootstrap already unpacked before the excludes existed
  find "$ROOTFS/usr/share/doc" -mindepth 1 -not -name copyright -not -type d -delete 2>/dev/null || true
  find "$ROOTFS/usr/share/doc" -mindepth 1 -type d -empty -delete 2>/dev/null || true
  find "$ROOTFS/usr/share/locale" -mindepth 1 -maxdepth 1 -not -name locale.alias -exec rm -rf {} + 2>/dev/null || true
  rm -rf "$ROOTFS"/var/cache/apt/archives/*.deb "$ROOTFS"/var/cache/apt/*.bin "$ROOTFS"/var/lib/apt/lists/* \
         "$ROOTFS"/usr/share/man/* "$ROOTFS"/usr/share/info/* "$ROOTFS"/usr/share/lintian/* \
         "$ROOTFS"/var/log/*.log "$ROOTFS"/var/cache/debconf/*-old "$ROOTFS"/tmp/* 2>/dev/null || true
  : > "$ROOTFS/etc/machine-id" || true

  t0=$SECONDS
  log "docker import -> $BASE_TAG"
  tar --numeric-owner --xattrs -C "$ROOTFS" -c . \
    | docker import --change 'CMD ["bash"]' --change 'ENV LANG=C.UTF-8' - "$BASE_TAG" >/dev/null
  log "import done in $((SECONDS - t0)) s"
  cleanup; trap - EXIT
else
  log "$BASE_TAG already exists; skipping debootstrap"
fi

# ---- 3: python:3.11-slim from the base -----------------------------------------
t0=$SECONDS
log "docker build -> $PY_TAG"
# Dockerfile on stdin, no build context. Legacy builder (no buildx needed).
DOCKER_BUILDKIT=0 docker build -q -t "$PY_TAG" - >/dev/null <<DOCKERFILE
FROM $BASE_TAG
ENV LANG=C.UTF-8 \\
    PATH=/usr/local/bin:/usr/local/sbin:/usr/sbin:/usr/bin:/sbin:/bin \\
    PIP_DISABLE_PIP_VERSION_CHECK=1 \\
    PYTHON_VERSION=3.11
RUN set -eux; \\
    apt-get update; \\
    DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends \\
        python3 python3-venv ca-certificates netbase tzdata; \\
    python3 -c 'import sys; assert sys.version_info[:2] == (3, 11), sys.version'; \\
    # a venv rooted at /usr/local gives /usr/local/bin/{python,python3,python3.11,pip,pip3}
    # and /usr/local/lib/python3.11/site-packages, like the official image, and pip
    # installs there freely (no PEP 668 "externally managed" refusal).
    python3 -m venv /usr/local; \\
    rm -rf /var/lib/apt/lists/* /var/cache/apt/archives/*.deb /var/cache/apt/*.bin /root/.cache; \\
    find /usr/local /usr/lib/python3.11 -depth -name __pycache__ -type d -prune -exec rm -rf {} + ; \\
    python --version; python3.11 --version; pip --version; pip3 --version
CMD ["python3"]
DOCKERFILE
log "python image built in $((SECONDS - t0)) s"

docker run --rm "$PY_TAG" python -c 'import sys, ssl, venv; print("ok", sys.version.split()[0], sys.executable)' >&2
log "done: $PY_TAG ($(docker image inspect -f '{{.Size}}' "$PY_TAG" | awk '{printf "%.0f MB", $1/1e6}')) in ${SECONDS} s total"
