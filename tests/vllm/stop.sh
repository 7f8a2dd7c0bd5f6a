#!/usr/bin/env bash
# Stop a server started by serve.sh, by the pid in its pid file.
#
#   bash tests/vllm/stop.sh --pid-file FILE [--timeout 30]
#
# Sends SIGTERM to the server's process group (serve.sh starts it with setsid,
# so pid == pgid and the group holds vLLM's EngineCore child), waits, then
# SIGKILLs the group if it is still there. Removes the pid file. Touches no
# other process.
set -euo pipefail

PID_FILE=""
TIMEOUT=30
while [[ $# -gt 0 ]]; do
  case "$1" in
    --pid-file) PID_FILE="$2"; shift 2 ;;
    --timeout) TIMEOUT="$2"; shift 2 ;;
    *) echo "[stop] unknown argument: $1" >&2; exit 2 ;;
  esac
done
[[ -n "$PID_FILE" ]] || { echo "[stop] --pid-file is required" >&2; exit 2; }
[[ -f "$PID_FILE" ]] || { echo "[stop] no pid file $PID_FILE (nothing to stop)"; exit 0; }
PID="$(cat "$PID_FILE")"
[[ "$PID" =~ ^[0-9]+$ ]] || { echo "[stop] bad pid in $PID_FILE: $PID" >&2; exit 1; }

group_alive() { kill -0 -- "-$PID" 2>/dev/null; }

if ! group_alive && ! kill -0 "$PID" 2>/dev/null; then
  echo "[stop] pid $PID is not running"
  rm -f "$PID_FILE"
  exit 0
fi

kill -TERM -- "-$PID" 2>/dev/null || kill -TERM "$PID" 2>/dev/null || true
for ((i = 0; i < TIMEOUT * 10; i++)); do
  group_alive || kill -0 "$PID" 2>/dev/null || break
  sleep 0.1
done
if group_alive || kill -0 "$PID" 2>/dev/null; then
  echo "[stop] pid $PID still alive after ${TIMEOUT}s; sending SIGKILL to its group"
  kill -KILL -- "-$PID" 2>/dev/null || kill -KILL "$PID" 2>/dev/null || true
  sleep 0.5
fi
rm -f "$PID_FILE"
echo "[stop] stopped vLLM pid $PID ($(awk "BEGIN{printf \"%.1f\", $i/10}")s)"
