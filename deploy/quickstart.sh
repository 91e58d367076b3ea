#!/usr/bin/env bash
# The README's first command: on a fresh Debian 12 machine, installs what is
# missing, builds Release, and runs the main job against an embedded SQLite
# database under ./var/.
#
# The main job, until the experiment runner lands: start metaadapt-server,
# record synthetic episodes (64x64 PNG frames, expert labels, overrides)
# through the real API with the client library's Recorder, record one expert
# lap of each car-racing train task with metaadapt-sim, train theta* and
# adapt it to a test task with each method (TrainingService), print the
# server's stats, and stop the server cleanly with SIGTERM.
set -euo pipefail
cd "$(dirname "$0")/.."
deploy/install_deps.sh
deploy/build.sh release

bin=build/release
mkdir -p var
db=${METAADAPT_DB:-var/metaadapt.db}
port_file=var/server.port
rm -f "$port_file"

"$bin/server/metaadapt-server" --listen=127.0.0.1:0 --db="$db" --port_file="$port_file" &
server_pid=$!
trap 'kill -TERM $server_pid 2>/dev/null || true' EXIT

for _ in $(seq 1 100); do
  [ -s "$port_file" ] && break
  kill -0 $server_pid 2>/dev/null || { echo "quickstart: metaadapt-server exited early" >&2; exit 1; }
  sleep 0.1
done
[ -s "$port_file" ] || { echo "quickstart: metaadapt-server did not report its port" >&2; exit 1; }
address=127.0.0.1:$(cat "$port_file")
echo "quickstart: metaadapt-server on $address, database $db"

"$bin/client/tools/metaadapt-ctl" wait --server="$address" --timeout_s=30
"$bin/client/tools/metaadapt-ctl" demo --server="$address" --episodes=3 --steps=200
echo "quickstart: one expert lap on each car-racing train task, recorded through the same API"
"$bin/client/sim/metaadapt-sim" record-expert --server="$address" --split=train --episodes=1 \
  --episode_prefix="quickstart-$(date +%s)-" --progress_seconds=0
echo "quickstart: theta* and its adaptation to a test task (synthetic feature-vector demonstrations)"
"$bin/client/tools/metaadapt-ctl" adapt-demo --server="$address"
echo "quickstart: server stats"
"$bin/client/tools/metaadapt-ctl" stats --server="$address"

kill -TERM $server_pid
wait $server_pid
trap - EXIT
echo "quickstart: done (database kept at $db)"
