#!/usr/bin/env bash
# The front page's first command (README.md): on a fresh Debian 12 machine, installs what is
# missing, builds Release, and runs the main job against an embedded SQLite
# database under ./var/.
#
# The main job: start metaadapt-server, then the experiment runner's quick
# scale (client/sim/experiments/quick.textproto): the paper's protocol end
# to end through the real API (expert laps on the six train tasks, the
# world model, theta* with a DAgger round, five supervised trials on the
# unseen 'night' task per method, each followed by that method's Adapt,
# and evaluations on held-out seeds), writing results/quick-<run id>/
# (results.md, results.csv, plots); then print the server's stats and stop
# it cleanly with SIGTERM.
set -euo pipefail
cd "$(dirname "$0")/.."
deploy/install_deps.sh
deploy/build.sh release

bin=build/release
mkdir -p var
db=${METAADAPT_DB:-var/metaadapt.db}
port_file=var/server.port
rm -f "$port_file"

"$bin/server/metaadapt-server" --listen=127.0.0.1:0 --insecure --db="$db" --port_file="$port_file" &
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
# METAADAPT_EXPERIMENT=tiny (or any config under client/sim/experiments/)
# runs another scale.
scale=${METAADAPT_EXPERIMENT:-quick}
run_id=$(date -u +%Y%m%dT%H%M%S)
results=${METAADAPT_RESULTS:-results/$scale-$run_id}
echo "quickstart: the experiment runner, $scale scale, run $run_id -> $results"
"$bin/client/sim/metaadapt-sim" experiment --server="$address" \
  --config="client/sim/experiments/$scale.textproto" --run_id="$run_id" --results="$results"
echo "quickstart: server stats"
"$bin/client/tools/metaadapt-ctl" stats --server="$address"

kill -TERM $server_pid
wait $server_pid
trap - EXIT
echo "quickstart: done: $results/results.md (database kept at $db)"
