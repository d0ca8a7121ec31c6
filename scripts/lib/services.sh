# Private, throwaway service instances for tests and benchmarks: sourced, not run.
#
#   source scripts/lib/services.sh
#   ensure_postgis            # apt-get installs PostgreSQL 15 + PostGIS 3 when missing
#   pg_start target/svc/pg    # initdb (once) and start on a free port; exports PG* vars
#   pg_stop target/svc/pg
#
# Instances listen on 127.0.0.1 only, on ports chosen free at start, with data under the
# given directory; nothing touches the machine's own services.

free_port() {
  python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])'
}

apt_install() {
  if [ "$(id -u)" != 0 ]; then
    echo "need root (or sudo) to apt-get install $*" >&2
    return 1
  fi
  if [ -z "${_PVFLEET_APT_UPDATED:-}" ]; then
    DEBIAN_FRONTEND=noninteractive apt-get update -qq >&2
    _PVFLEET_APT_UPDATED=1
  fi
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "$@" >&2
}

# The console's browser tests and benchmark: Debian's Chromium and Node.js (apt-get when
# missing) and puppeteer-core in tests/console (npm ci; it downloads no browser).
ensure_browser() {
  command -v chromium >/dev/null || apt_install chromium
  command -v node >/dev/null || apt_install nodejs npm
  (cd tests/console && { [ -d node_modules/puppeteer-core ] || npm ci --no-audit --no-fund --loglevel=error; })
}

pg_bindir() {
  ls -d /usr/lib/postgresql/*/bin 2>/dev/null | sort -V | tail -1
}

ensure_postgis() {
  local bin
  bin=$(pg_bindir)
  if [ -z "$bin" ] || ! ls /usr/share/postgresql/*/extension/postgis.control >/dev/null 2>&1; then
    echo "installing PostgreSQL 15 and PostGIS 3 (apt-get)..." >&2
    apt_install postgresql-15 postgresql-15-postgis-3
  fi
}

# Runs a command as the postgres user (initdb refuses root).
as_pg() {
  if [ "$(id -u)" = 0 ]; then
    runuser -u postgres -- "$@"
  else
    "$@"
  fi
}

pg_start() {
  local dir=$1 bin port
  bin=$(pg_bindir)
  mkdir -p "$dir"
  dir=$(cd "$dir" && pwd)
  [ "$(id -u)" = 0 ] && chown postgres "$dir"
  if [ ! -f "$dir/data/PG_VERSION" ]; then
    as_pg "$bin/initdb" -D "$dir/data" -U postgres --auth=trust -E UTF8 --no-locale >/dev/null
  fi
  port=$(free_port)
  # Tests trade durability for speed; benchmarks (PG_DURABLE=1) keep PostgreSQL's defaults.
  local opts="-p $port -k $dir -c listen_addresses=127.0.0.1"
  [ "${PG_DURABLE:-0}" = 1 ] || opts="$opts -c fsync=off -c synchronous_commit=off"
  # Extra server settings for diagnosis, e.g. PG_EXTRA_OPTS="-c shared_preload_libraries=auto_explain".
  opts="$opts ${PG_EXTRA_OPTS:-}"
  as_pg "$bin/pg_ctl" -D "$dir/data" -l "$dir/log" -w -t 60 -o "$opts" start >/dev/null
  export PGHOST=127.0.0.1 PGPORT=$port PGUSER=postgres PGDATABASE=postgres
  export PVTEST_DATABASE_URL="postgres://postgres@127.0.0.1:$port/postgres"
}

pg_stop() {
  local dir=$1
  [ -f "$dir/data/postmaster.pid" ] && as_pg "$(pg_bindir)/pg_ctl" -D "$dir/data" -m fast -w stop >/dev/null
  return 0
}

ensure_mosquitto() {
  if ! command -v mosquitto >/dev/null && [ ! -x /usr/sbin/mosquitto ]; then
    echo "installing Mosquitto (apt-get)..." >&2
    apt_install mosquitto mosquitto-clients
  fi
  export PVTEST_MOSQUITTO=$(command -v mosquitto || echo /usr/sbin/mosquitto)
}
