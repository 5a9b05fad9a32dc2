#!/usr/bin/env bash
# Make sure the Redis and PostgreSQL servers the tests use answer on loopback; start them if not.
# The start commands are the ones this machine image uses (see the env notes in the README).
set -euo pipefail

redis_up() { redis-cli -h 127.0.0.1 -p 6379 ping 2>/dev/null | grep -q PONG; }
pg_up() { pg_isready -h 127.0.0.1 -p 5432 -q 2>/dev/null; }

if ! redis_up; then
  echo "ensure_services: starting Redis on 127.0.0.1:6379"
  mkdir -p /var/lib/redis /var/log/redis
  redis-server --daemonize yes --bind 127.0.0.1 -::1 --port 6379 --save "" --appendonly no \
    --dir /var/lib/redis --logfile /var/log/redis/ci.log
fi
if ! pg_up; then
  echo "ensure_services: starting PostgreSQL on 127.0.0.1:5432"
  pg_ctlcluster --skip-systemctl-redirect "$(ls /etc/postgresql | head -1)" main start
fi
for _ in $(seq 1 30); do
  if redis_up && pg_up; then
    echo "ensure_services: Redis and PostgreSQL answer"
    exit 0
  fi
  sleep 1
done
echo "ensure_services: Redis or PostgreSQL did not come up" >&2
exit 1
