#!/usr/bin/env bash
# Starts a single-node Ray "cluster" (the head only) that listens on 127.0.0.1
# only. The tests start and stop their own; use this one for local runs:
#
#   cluster/start_local.sh            # 2 CPUs, GCS on 127.0.0.1:6379
#   rllib train file tuned_examples/coinrun_short.yaml --ray-address 127.0.0.1:6379
#   cluster/stop_local.sh
#
# Why the variable: without RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0 Ray ignores
# --node-ip-address=127.0.0.1 and binds to the machine's network address.
set -euo pipefail
export RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0
# Explicit auth mode: a head turns token auth on by itself when
# ~/.ray/auth_token exists, drivers connecting by address do not (see
# dve_rllib/ray_local.py). Export RAY_AUTH_MODE=token (for head and drivers)
# to use token authentication.
export RAY_AUTH_MODE="${RAY_AUTH_MODE:-disabled}"
NUM_CPUS="${NUM_CPUS:-2}"
PORT="${RAY_PORT:-6379}"
ray start --head \
  --num-cpus="$NUM_CPUS" \
  --node-ip-address=127.0.0.1 \
  --port="$PORT" \
  --include-dashboard=false \
  --disable-usage-stats
echo "Ray head on 127.0.0.1:$PORT with $NUM_CPUS CPUs; connect with --ray-address 127.0.0.1:$PORT"
