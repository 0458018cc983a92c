#!/usr/bin/env bash
# GPU throughput of DVEPPO on ProcGen: one GPU learner, 4 / 8 / 16 env runners, scalar vs
# DVE critic, at the paper's per-learner setting (64 envs x 256 steps, 3 epochs, 8
# minibatches). Writes benchmarks/out/gpu.json (env steps/s, phases, the learner's peak GPU
# memory, the DVE overhead per env-runner count) in under 10 minutes on a 16-core, 1-GPU
# machine: each run is capped, and no new run starts after DEADLINE_S seconds.
#
#   bash benchmarks/gpu.sh                      # from the repository root
#   ENV_RUNNERS="8 16" DEADLINE_S=400 bash benchmarks/gpu.sh
#   TORCH_WHEEL_DIR=/wheels bash benchmarks/gpu.sh   # offline: torch's CUDA wheel from a folder
#
# Installs the CUDA build of the pinned torch (2.13.0, PyTorch's cu128 index) when the
# installed torch has no CUDA, then this project (pip install -e .). Ray listens on
# 127.0.0.1 only (a local head started by benchmarks/throughput.py).
set -euo pipefail
cd "$(dirname "$0")/.."

TORCH_VERSION=2.13.0
TORCH_INDEX_URL=${TORCH_INDEX_URL:-https://download.pytorch.org/whl/cu128}
ENV_RUNNERS=${ENV_RUNNERS:-"4 8 16"}
DEADLINE_S=${DEADLINE_S:-480}   # no run starts later than this (seconds since the start)
RUN_LIMIT_S=${RUN_LIMIT_S:-240} # one env-runner count (scalar + dve)
OUT_DIR=${OUT_DIR:-benchmarks/out}
START=$(date +%s)
mkdir -p "$OUT_DIR/gpu_runs"

if ! command -v nvidia-smi >/dev/null || ! nvidia-smi -L >/dev/null 2>&1; then
    echo "benchmarks/gpu.sh: no NVIDIA GPU visible (nvidia-smi -L failed); nothing measured" >&2
    exit 2
fi
nvidia-smi -L

has_cuda_torch() {
    python - <<'EOF' 2>/dev/null
import sys, torch
sys.exit(0 if torch.cuda.is_available() else 1)
EOF
}
if ! has_cuda_torch; then
    echo "installing torch==${TORCH_VERSION} with CUDA ..."
    if [[ -n "${TORCH_WHEEL_DIR:-}" ]]; then
        pip install -q --no-index --find-links "$TORCH_WHEEL_DIR" "torch==${TORCH_VERSION}"
    else
        pip install -q "torch==${TORCH_VERSION}" --index-url "$TORCH_INDEX_URL"
    fi
fi
python -c "import dve_rllib" 2>/dev/null || pip install -q -e .
has_cuda_torch || { echo "benchmarks/gpu.sh: torch still sees no CUDA device" >&2; exit 2; }

CPUS=$(nproc)
for runners in $ENV_RUNNERS; do
    elapsed=$(( $(date +%s) - START ))
    if (( elapsed > DEADLINE_S )); then
        echo "skipping $runners env runners: ${elapsed} s elapsed (DEADLINE_S=$DEADLINE_S)"
        continue
    fi
    if (( runners + 1 > CPUS )); then
        echo "skipping $runners env runners: this machine has $CPUS CPUs"
        continue
    fi
    echo "== $runners env runners =="
    # The plain-torch bound is a CPU figure: --no-bound here.
    timeout "$RUN_LIMIT_S" python benchmarks/throughput.py \
        --paper-scale --gpu --env-runners "$runners" --num-cpus "$CPUS" \
        --variants scalar dve --warmup 1 --iterations 2 --no-bound \
        --out "$OUT_DIR/gpu_runs/env_runners_${runners}.json" \
        || echo "the $runners-env-runner run failed or ran past ${RUN_LIMIT_S} s"
done

python - "$OUT_DIR" "$START" <<'EOF'
import json, os, subprocess, sys, time
from pathlib import Path

out_dir, start = Path(sys.argv[1]), float(sys.argv[2])
runs = []
for path in sorted((out_dir / "gpu_runs").glob("env_runners_*.json"), key=lambda p: int(p.stem.split("_")[-1])):
    report = json.loads(path.read_text())
    by_variant = {r["variant"]: r for r in report["results"]}
    runs.append({
        "env_runners": report["setting"]["env_runners"],
        "env_steps_per_second": {v: r["env_steps_per_second"] for v, r in by_variant.items()},
        "dve_overhead": report.get("dve_overhead"),
        "learner_device": {v: r["learner_device"] for v, r in by_variant.items()},
        "phases_median_s": {v: r["phases_median_s"] for v, r in by_variant.items()},
        "setting": report["setting"],
        "source": str(path),
    })
gpu = subprocess.run(["nvidia-smi", "--query-gpu=name,memory.total", "--format=csv,noheader"],
                     capture_output=True, text=True).stdout.strip()
summary = {"gpu": gpu, "cpus": os.cpu_count(), "wall_s": time.time() - start, "runs": runs}
tmp = out_dir / "gpu.json.tmp"
tmp.write_text(json.dumps(summary, indent=2))
os.replace(tmp, out_dir / "gpu.json")
print(f"\n{gpu}; {summary['wall_s']:.0f} s")
print("env runners  scalar steps/s  dve steps/s  DVE overhead  peak GPU memory (GiB)")
for run in runs:
    sps = run["env_steps_per_second"]
    mem = [d[0].get("max_memory_allocated_gib") for d in run["learner_device"].values() if d]
    overhead = run["dve_overhead"]
    print(f"{run['env_runners']:>11}  {sps.get('scalar', float('nan')):>14.0f}  "
          f"{sps.get('dve', float('nan')):>11.0f}  "
          f"{'' if overhead is None else f'{100 * overhead:+.1f}%':>12}  "
          f"{max((m for m in mem if m is not None), default=float('nan')):.2f}")
print(f"written: {out_dir / 'gpu.json'}")
EOF
