#!/usr/bin/env bash
# A base image for our Dockerfile made here, for machines that reach no image registry:
# Debian bookworm's minimal system with its Python 3.11 (python3, venv, the CA
# certificates), from debootstrap, turned into an image by `docker import`. Prints its tag.
#
#   BASE_IMAGE=$(bash deploy/docker/base-image.sh)
#   docker build --build-arg BASE_IMAGE="$BASE_IMAGE" …
#
# The tag is a digest of this script, so a machine that has the image skips the 40 s of
# debootstrap, and a change here makes a new one. DEBIAN_MIRROR picks the mirror
# (debootstrap's default otherwise). Needs root and debootstrap.
set -euo pipefail

SUITE=bookworm
PACKAGES=python3,python3-venv,ca-certificates
tag="hypereyes-base:$SUITE-$(sha256sum "$0" | cut -c1-12)"

if docker image inspect "$tag" >/dev/null 2>&1; then
  echo "$tag"
  exit 0
fi
command -v debootstrap >/dev/null || { echo "base-image: debootstrap is not installed" >&2; exit 1; }

root=$(mktemp -d "${TMPDIR:-/tmp}/hypereyes-base.XXXXXX")
trap 'rm -rf "$root"' EXIT
echo "base-image: debootstrap $SUITE ($PACKAGES) into $root" >&2
if ! debootstrap --variant=minbase --include="$PACKAGES" "$SUITE" "$root" ${DEBIAN_MIRROR:-} \
  >"$root.log" 2>&1; then
  tail -20 "$root.log" >&2
  echo "base-image: debootstrap failed (log above)" >&2
  rm -f "$root.log"
  exit 1
fi
rm -f "$root.log"
# What a container never uses: the downloaded packages, the package lists, documentation.
rm -rf "$root"/var/cache/apt/archives/*.deb "$root"/var/lib/apt/lists/* \
  "$root"/usr/share/doc/* "$root"/usr/share/man/* "$root"/usr/share/info/* "$root"/tmp/*
tar -C "$root" --numeric-owner -c . \
  | docker import --change 'CMD ["python3"]' --message "debootstrap $SUITE $PACKAGES" - "$tag" >/dev/null
echo "$tag"
