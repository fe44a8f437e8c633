#!/usr/bin/env bash
# Accounts, passwords, a private CA and the router's certificate for docker/compose.yaml.
#   docker/make-secrets.sh [DIR] [ROBOT ...]     (default: docker/secrets, robot r1)
# The router's certificate is valid for "router" (its compose name), localhost and this
# host's name; add more with ZENLOC_CERT_HOSTS="lan-host 10.0.0.5".
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
dir="${1:-$here/secrets}"
shift || true
robots=("${@:-r1}")
zenloc="${ZENLOC:-$here/../.venv/bin/zenloc}"
command -v "$zenloc" > /dev/null || zenloc=zenloc

umask 077  # the directory is the owner's alone; the files in it are readable for the containers' user
mkdir -p "$dir"
users="$dir/users.txt"
: > "$users"
for account in zenloc operator "${robots[@]}"; do  # operator: zenloc status, dashboards
  pw="$(openssl rand -hex 24)"
  printf '%s\n' "$pw" > "$dir/$account.pw"
  printf '%s:%s\n' "$account" "$pw" >> "$users"
done
# the PostgreSQL store's password (the postgres container sets it, the service hosts log in with it)
openssl rand -hex 24 > "$dir/store.pw"
hosts=(--host router --host localhost --host 127.0.0.1 --host "$(hostname)")
for h in ${ZENLOC_CERT_HOSTS:-}; do hosts+=(--host "$h"); done
"$zenloc" certs "$dir" "${hosts[@]}" > /dev/null
chmod 644 "$dir"/*.pem "$dir"/*.pw "$dir"/users.txt "$dir"/router.key  # read by the containers' user
echo "secrets in $dir: accounts zenloc operator ${robots[*]}; CA $dir/ca.pem; store password $dir/store.pw"
