#!/usr/bin/env bash
# The README's first command: on a fresh Debian 12 machine, installs what is
# missing, builds Release, and runs the main job against an embedded SQLite
# database under ./var/.
#
# The main job, until the experiment runner lands: start metaadapt-server,
# record synthetic episodes (64x64 PNG frames, expert labels, overrides)
# through the real API with the client library's Recorder, record expert
# laps of each car-racing train task with metaadapt-sim, train the world
# model (V, M) on them and save its reconstruction sheet, train theta* on
# the world model's states, run a supervised trial on a test task with that
# policy driving through the client Agent, train theta* and adapt it to a
# test task with each method on synthetic feature vectors, print the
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
sim_train=classic,classic-bright,dusk,meadow,asphalt,spring
echo "quickstart: the world model (V, then M) on those expert frames; the sheet shows frames over their decodings"
# 6 epochs of batch 32 at Adam 1e-3 (World Models' 1e-4 needs many more
# steps than one lap per task gives) take about 80 s on 2 cores.
"$bin/client/tools/metaadapt-ctl" train-world-model --server="$address" --tasks="$sim_train" \
  --vae_epochs="${METAADAPT_QUICKSTART_VAE_EPOCHS:-6}" --vae_batch_size=32 --vae_learning_rate=0.001 \
  --mdn_epochs="${METAADAPT_QUICKSTART_MDN_EPOCHS:-10}"
"$bin/client/tools/metaadapt-ctl" world-model --server="$address" --sheet=var/reconstruction_sheet.png \
  | grep -E '"version"|"stateDim"|"finalReconstructionLoss"|"finalMdnNll"|"frames"|parameters:|sheet'
echo "quickstart: theta* on the world model's states of the car-racing demonstrations"
"$bin/client/tools/metaadapt-ctl" train-policy --server="$address" --tasks="$sim_train" --policy_steps=5000 \
  --alpha=0.05
echo "quickstart: a supervised trial on the unseen 'night' task, theta* driving through the client Agent"
"$bin/client/sim/metaadapt-sim" trial --server="$address" --task=night --policy_task= --episodes=1 \
  --progress_seconds=0
echo "quickstart: theta* and its adaptation to a test task (synthetic feature-vector demonstrations)"
"$bin/client/tools/metaadapt-ctl" adapt-demo --server="$address"
echo "quickstart: server stats"
"$bin/client/tools/metaadapt-ctl" stats --server="$address"

kill -TERM $server_pid
wait $server_pid
trap - EXIT
echo "quickstart: done (database kept at $db)"
