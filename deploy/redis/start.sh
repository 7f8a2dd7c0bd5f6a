#!/bin/sh
# Redis for HyperEyes Serve (docker compose): durable, and open only to the ACL user
# `hypereyes`, whose password comes from REDIS_PASSWORD. The ACL is written to a file
# readable by Redis alone (never to the command line, where `ps` would show it); the
# default user is off, so an unauthenticated client can do nothing.
#
# The user may touch our keys (`hx:*`) and channels (`hx:*`) only, with the commands the
# services use: reads, writes, streams, scripts, pub/sub, transactions; nothing that
# administers the server (CONFIG, FLUSHALL, KEYS, DEBUG…). A test runs the whole stack on
# exactly this rule (tests/integration/test_deployment_security.py).
set -eu
: "${REDIS_PASSWORD:?set REDIS_PASSWORD (e.g. openssl rand -hex 32)}"
umask 077
conf=/tmp/hypereyes-redis.conf
cat > "$conf" <<CONF
user default off
user hypereyes on >${REDIS_PASSWORD} resetkeys ~hx:* resetchannels &hx:* -@all +@read +@write +@stream +@scripting +@pubsub +@transaction +@connection +@fast -@dangerous +info +cluster|slots +cluster|shards
CONF
# Every write in the append-only file, fsynced each second (a crash loses at most about a
# second); a snapshot as well, every minute with 1,000 writes. REDIS_PORT (6379) is for
# hosts where Redis shares the network with others (docker-compose.hostnet.yml).
# Memory: at most REDIS_MAXMEMORY, and never evict (the run store must not lose a run
# silently): past it, a write fails and the gateway answers 503 with Retry-After
# (docs/operations.md#redis-memory).
exec redis-server "$conf" --port "${REDIS_PORT:-6379}" --appendonly yes --appendfsync everysec --save "60 1000" \
  --maxmemory "${REDIS_MAXMEMORY:-768mb}" --maxmemory-policy noeviction "$@"
