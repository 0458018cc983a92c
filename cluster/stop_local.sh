#!/usr/bin/env bash
# Stops the Ray processes that cluster/start_local.sh started on this machine.
set -euo pipefail
ray stop --force
