#!/usr/bin/env bash
# Build the Dockerfile and run the image: the API and the `vts feed` entry point, smoke-tested.
#
# No container engine is needed: buildah (vfs storage, chroot isolation) builds the Dockerfile on a
# Debian 12 + Python 3.11 base made here with debootstrap and passed as PYTHON_IMAGE (what
# python:3.11-slim-bookworm is, built from Debian's packages; with this machine's CA bundle and a
# pip config naming it, as a site's own base image would carry). The base is cached in buildah's
# storage between runs on the same machine, and so are the build's layers.
#
#   bash scripts/image_test.sh          # or: make image-test
#
# Then, as uid 10001 from the built image: `vts serve` on 127.0.0.1, readiness, ingest, a forecast
# and /metrics checked by scripts/image_smoke.py; `vts feed` (the same image) posts a real NMEA log
# (tests/data) to it and exits 0; the torch-free image holds no training code.
# Needs root (apt-get, chroot). Environment: VTS_IMAGE_BASE (default localhost/vts-py311-base:
# bookworm), VTS_IMAGE_PORT (default a free port), DEBIAN_MIRROR (default deb.debian.org),
# VTS_IMAGE_ROOTFS (a tree debootstrapped as below, to make the base from without debootstrap).
set -euo pipefail
cd "$(dirname "$0")/.."

BASE=${VTS_IMAGE_BASE:-localhost/vts-py311-base:bookworm}
IMAGE=localhost/vts-forecast:image-test
MIRROR=${DEBIAN_MIRROR:-http://deb.debian.org/debian}
PY=${PYTHON:-.venv/bin/python}
export STORAGE_DRIVER=vfs BUILDAH_ISOLATION=chroot
started=$(date +%s)
log() { echo "image-test [$(($(date +%s) - started)) s]: $*" >&2; }

if ! command -v buildah >/dev/null || ! command -v debootstrap >/dev/null; then
  log "installing buildah and debootstrap (apt-get)"
  apt-get update -qq
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq buildah debootstrap >/dev/null
fi

# --- the base image: Debian 12 minbase + python3.11 + venv, cached in buildah's storage ---------
if ! buildah images --quiet "$BASE" >/dev/null 2>&1; then
  if [ -n "${VTS_IMAGE_ROOTFS:-}" ]; then
    root=$VTS_IMAGE_ROOTFS # a tree debootstrapped as below, reused (and changed in place)
    log "making the base $BASE from $root"
  else
    log "making the base $BASE with debootstrap (once per machine, about 3 min)"
    root=$(mktemp -d /tmp/vts-base.XXXXXX)
    trap 'rm -rf "$root"' EXIT
    # debootstrap does not resolve virtual packages: python3.11-venv needs python3-distutils.
    if ! debootstrap --variant=minbase \
      --include=python3,python3.11,python3.11-venv,python3-distutils,python3-pip-whl,python3-setuptools-whl,ca-certificates \
      bookworm "$root" "$MIRROR" >/dev/null; then
      tail -20 "$root/debootstrap/debootstrap.log" >&2 || true
      log "debootstrap failed"
      exit 1
    fi
  fi
  ln -sf python3.11 "$root/usr/bin/python"
  ln -sf python3.11 "$root/usr/bin/python3"
  # This machine's CA bundle (TLS to the package index may be inspected) and a pip config naming it.
  cp /etc/ssl/certs/ca-certificates.crt "$root/etc/ssl/certs/ca-certificates.crt"
  printf '[global]\ncert = /etc/ssl/certs/ca-certificates.crt\n' >"$root/etc/pip.conf"
  rm -rf "$root"/var/cache/apt/archives/*.deb "$root"/var/lib/apt/lists/*
  ctr=$(buildah from scratch)
  mnt=$(buildah mount "$ctr")
  cp -a "$root"/. "$mnt"/
  buildah umount "$ctr" >/dev/null
  buildah config --env PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin \
    --env LANG=C.UTF-8 --cmd python3 "$ctr"
  buildah commit --quiet "$ctr" "$BASE" >/dev/null
  buildah rm "$ctr" >/dev/null
  if [ -z "${VTS_IMAGE_ROOTFS:-}" ]; then
    rm -rf "$root"
    trap - EXIT
  fi
fi

# --- build the Dockerfile ------------------------------------------------------------------------
# vfs keeps a whole copy of the tree per layer: past 6 GB, drop the unnamed layers (the next build
# then reinstalls the dependencies, about a minute).
storage=$(buildah info --format '{{.store.GraphRoot}}' 2>/dev/null || echo /var/lib/containers/storage)
if [ "$(du -sm "$storage" 2>/dev/null | cut -f1)" -gt 6000 ]; then
  log "pruning unnamed images in $storage"
  buildah rmi --prune >/dev/null || true
fi
log "building the Dockerfile on $BASE"
# docker format: OCI images have no HEALTHCHECK.
buildah bud --quiet --layers --format docker --build-arg "PYTHON_IMAGE=$BASE" -t "$IMAGE" \
  -f Dockerfile . >/dev/null

ctr=$(buildah from "$IMAGE")
serve_pid=""
cleanup() {
  if [ -n "$serve_pid" ]; then
    kill "$serve_pid" 2>/dev/null || true
    wait "$serve_pid" 2>/dev/null || true
  fi
  buildah rm "$ctr" >/dev/null 2>&1 || true
}
trap cleanup EXIT

user=$(buildah inspect --type container --format '{{.OCIv1.Config.User}}' "$ctr")
[ "$user" = "10001:10001" ] || { log "the image's user is '$user', expected 10001:10001"; exit 1; }
health=$(buildah inspect --type image --format '{{.Docker.Config.Healthcheck.Test}}' "$IMAGE")
case "$health" in *"/healthz"*) ;; *) log "no /healthz HEALTHCHECK in the image: $health"; exit 1 ;; esac
[ "$(buildah run "$ctr" -- id -u)" = 10001 ] || { log "buildah run is not uid 10001"; exit 1; }
buildah run "$ctr" -- python -c "
import importlib.util, sys
missing = [m for m in ('fastapi', 'onnxruntime', 'pyais', 'service.feed') if not importlib.util.find_spec(m)]
present = [m for m in ('torch', 'polars', 'training') if importlib.util.find_spec(m)]
assert not missing and not present, (missing, present)
"

# --- the API, as the image runs it (its CMD, its user), on a loopback port -----------------------
port=${VTS_IMAGE_PORT:-$("$PY" -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')}
log "serving the image on 127.0.0.1:$port"
buildah run "$ctr" -- python -m service.cli serve --host 127.0.0.1 --port "$port" \
  >"${TMPDIR:-/tmp}/vts-image-serve.log" 2>&1 &
serve_pid=$!

# --- the feed entry point from the same image: a real NMEA log (mounted read-only) into the API ---
"$PY" scripts/image_smoke.py --api "http://127.0.0.1:$port" --wait-ready 60 --phase before-feed
log "vts feed from the image: tests/data/dma_ais_sample_2013-11-12_excerpt.txt.gz"
buildah run --volume "$PWD/tests/data:/data:ro" "$ctr" -- \
  python -m service.cli feed /data/dma_ais_sample_2013-11-12_excerpt.txt.gz \
  --api "http://127.0.0.1:$port" --progress-s 3600 2>"${TMPDIR:-/tmp}/vts-image-feed.log"
grep -q "decoded 1014, posted 1014" "${TMPDIR:-/tmp}/vts-image-feed.log" || {
  cat "${TMPDIR:-/tmp}/vts-image-feed.log" >&2
  log "the feed did not post the log's 1,014 reports"
  exit 1
}
"$PY" scripts/image_smoke.py --api "http://127.0.0.1:$port" --phase after-feed
log "passed"
