#!/usr/bin/env bash
# make test-containers: our images built and run on a real Docker engine (tests/containers).
# Installs Debian's docker.io and debootstrap when missing, starts dockerd when no engine
# answers (and stops it after), makes the local base image (deploy/docker/base-image.sh,
# skipped when it exists), then runs the tier, whose first step builds every image.
# Arguments go to pytest.
set -euo pipefail
cd "$(dirname "$0")/../.."

missing=()
command -v dockerd >/dev/null || missing+=(docker.io)
command -v debootstrap >/dev/null || missing+=(debootstrap)
if ((${#missing[@]})); then
  echo "installing Debian's ${missing[*]} for the container tier"
  export DEBIAN_FRONTEND=noninteractive
  apt-get install -y -qq "${missing[@]}" >/dev/null 2>&1 \
    || { apt-get update -qq && apt-get install -y -qq "${missing[@]}" >/dev/null; }
fi

if ! docker info >/dev/null 2>&1; then
  log=$(mktemp "${TMPDIR:-/tmp}/dockerd.XXXXXX.log")
  echo "starting dockerd (log: $log)"
  dockerd >"$log" 2>&1 &
  dockerd_pid=$!
  # Stopped as it was found: the engine this script started goes with it.
  trap 'kill "$dockerd_pid" 2>/dev/null && wait "$dockerd_pid" 2>/dev/null; rm -f "$log"' EXIT
  for _ in $(seq 60); do
    docker info >/dev/null 2>&1 && break
    kill -0 "$dockerd_pid" 2>/dev/null || break
    sleep 1
  done
  docker info >/dev/null 2>&1 || { tail -20 "$log" >&2; echo "dockerd did not start" >&2; exit 1; }
fi

start=$(date +%s)
BASE_IMAGE=$(bash deploy/docker/base-image.sh)
export BASE_IMAGE
echo "base image $BASE_IMAGE ($(($(date +%s) - start)) s)"
set +e
.venv/bin/python -m pytest tests/containers -m containers -o addopts= -o timeout=900 \
  -p no:cacheprovider "$@"
status=$?
echo "container tier: $(($(date +%s) - start)) s"
exit $status
