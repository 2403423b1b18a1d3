#!/usr/bin/env bash
# Local PostgreSQL for the registry tests (Debian's `postgresql` package), on 127.0.0.1 only.
#   .ci/postgres.sh start   -> prints a SQLAlchemy URL on stdout, exit 0; exit 1 if unavailable
#   .ci/postgres.sh status  -> exit 0 if the server is running
#   .ci/postgres.sh stop    -> stops the server if `start` started it
# Idempotent: a server already running in the data directory is reused.
# Settings: FLEET_PG_DIR (default /tmp/fleet-ci-postgres), FLEET_PG_PORT (default 54329),
# FLEET_PG_BIN (PostgreSQL's bin directory; default the newest /usr/lib/postgresql/*/bin).
set -euo pipefail
DIR=${FLEET_PG_DIR:-/tmp/fleet-ci-postgres}
PORT=${FLEET_PG_PORT:-54329}
DB=fleet_test
log() { echo "postgres.sh: $*" >&2; }

find_bin() {
  local d
  d=${FLEET_PG_BIN:-$(ls -d /usr/lib/postgresql/*/bin 2>/dev/null | sort -V | tail -n 1 || true)}
  [ -n "$d" ] && [ -x "$d/initdb" ] && echo "$d"
}

as_owner() {  # initdb and postgres refuse to run as root: run them as the postgres user then
  if [ "$(id -u)" = 0 ]; then runuser -u postgres -- "$@"; else "$@"; fi
}

start() {
  local bin
  bin=$(find_bin || true)
  if [ -z "$bin" ]; then
    if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
      log "installing Debian's postgresql package"
      if ! DEBIAN_FRONTEND=noninteractive apt-get install -y -q postgresql >&2; then
        apt-get update -q >&2 && DEBIAN_FRONTEND=noninteractive apt-get install -y -q postgresql >&2 || true
      fi
      bin=$(find_bin || true)
    fi
    [ -n "$bin" ] || { log "PostgreSQL is not installed and cannot be installed here"; return 1; }
  fi
  if [ "$(id -u)" = 0 ] && ! id postgres >/dev/null 2>&1; then log "no postgres user"; return 1; fi
  mkdir -p "$DIR"
  [ "$(id -u)" = 0 ] && chown postgres "$DIR"
  if [ ! -f "$DIR/data/PG_VERSION" ]; then
    log "initdb in $DIR/data"
    as_owner "$bin/initdb" -D "$DIR/data" -U postgres -A trust -E UTF8 --no-locale >/dev/null
  fi
  if ! as_owner "$bin/pg_ctl" -D "$DIR/data" status >/dev/null 2>&1; then
    log "starting on 127.0.0.1:$PORT"
    as_owner "$bin/pg_ctl" -D "$DIR/data" -l "$DIR/server.log" -w -t 60 start \
      -o "-c listen_addresses=127.0.0.1 -p $PORT -k $DIR -c fsync=off -c max_connections=200" >/dev/null
    touch "$DIR/started-by-ci"
  fi
  local psql=("$bin/psql" -h 127.0.0.1 -p "$PORT" -U postgres -qtA)
  if [ "$("${psql[@]}" -d postgres -c "SELECT 1 FROM pg_database WHERE datname = '$DB'")" != 1 ]; then
    "${psql[@]}" -d postgres -c "CREATE DATABASE $DB" >/dev/null
  fi
  echo "postgresql+psycopg://postgres@127.0.0.1:$PORT/$DB"
}

stop() {
  local bin
  bin=$(find_bin || true)
  if [ -n "$bin" ] && [ -f "$DIR/started-by-ci" ]; then
    as_owner "$bin/pg_ctl" -D "$DIR/data" -m fast -w stop >/dev/null 2>&1 || true
    rm -f "$DIR/started-by-ci"
  fi
}

status() {
  local bin
  bin=$(find_bin || true)
  [ -n "$bin" ] && [ -f "$DIR/data/PG_VERSION" ] && as_owner "$bin/pg_ctl" -D "$DIR/data" status >/dev/null 2>&1
}

case "${1:-}" in
  start) start ;;
  status) status ;;
  stop) stop ;;
  *) echo "usage: $0 start|status|stop" >&2; exit 2 ;;
esac
