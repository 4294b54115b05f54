#!/usr/bin/env bash
# Three trials: six processes insert and read 20 KB entries in one database, three of them SIGKILLed
# mid-write, then six fresh processes do the same on the database as it was left. Each process prints its
# open time, its mean and worst statement time and its failures; a stall shows as a worst of seconds
# (cubecl's busy timeout is 5 s) or as failures.
set -uo pipefail
cd "$(dirname "$0")"
cargo build --release --offline -q --target-dir "${CARGO_TARGET_DIR:-target}" || exit 1
bin=${CARGO_TARGET_DIR:-target}/release/turso-probe
db=$(mktemp -d)/default.db
trap 'rm -rf "$(dirname "$db")"' EXIT
for trial in 1 2 3; do
  echo "trial $trial: six at once, three killed mid-write"
  for i in 0 1 2 3 4 5; do "$bin" "$db" "$i" 400 0 > "$db.p$i" 2>&1 & done
  sleep "0.$((3 + trial))"; pkill -KILL -f "turso-probe $db [024] "; wait 2>/dev/null
  cat "$db".p[135]
  echo "trial $trial: six fresh processes"
  for i in 0 1 2 3 4 5; do timeout 120 "$bin" "$db" $((i + 10 * trial)) 200 0 & done; wait
done
