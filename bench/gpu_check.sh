#!/usr/bin/env bash
# The short GPU run of calibrated PETS (issue 17): on a machine with CUDA, check the device,
# time the planning step at the paper's HalfCheetah settings (bench/mbrl_planning.py), then run
# a short HalfCheetah job at those settings with --device cuda (calibrated and uncalibrated, one
# seed, a random trial and three model trials of 200 steps) and write seconds per step and the
# trials' returns. Budget: under 10 minutes (150 s + 390 s of time limits, plus start-up).
# On a machine without CUDA it says so and exits 0.
#
# Usage: bash bench/gpu_check.sh [OUT]   (default OUT: bench/out/gpu_check; needs `make venv`)
set -euo pipefail
cd "$(dirname "$0")/.."
PY="${PY:-.venv/bin/python}"
OUT="${1:-bench/out/gpu_check}"
if ! command -v nvidia-smi > /dev/null 2>&1 && [ ! -e /dev/nvidiactl ]; then
  echo "gpu_check: no CUDA device here (no nvidia-smi, no /dev/nvidiactl); nothing to run"
  exit 0
fi
if [ ! -x "$PY" ]; then
  echo "gpu_check: $PY not found: run \`make venv\` first (or set PY)" >&2
  exit 1
fi
if ! "$PY" -c "import torch, sys; sys.exit(0 if torch.cuda.is_available() else 1)" 2>/dev/null; then
  echo "gpu_check: no CUDA device here (torch.cuda.is_available() is False); nothing to run"
  exit 0
fi
mkdir -p "$OUT"
"$PY" - <<'PY' | tee "$OUT/device.txt"
import torch
print("torch", torch.__version__, "cuda", torch.version.cuda)
for i in range(torch.cuda.device_count()):
    p = torch.cuda.get_device_properties(i)
    print(f"device {i}: {p.name}, {p.total_memory / 2**30:.1f} GiB")
PY
# seconds per planning step at the paper's settings (500/50/5, horizon 30, 20 particles, 5 x 4 x 200)
timeout 150 "$PY" bench/mbrl_planning.py --tasks HalfCheetah-v5 --steps 5 --device cuda \
  --out "$OUT/planning.json" || echo "gpu_check: the planning benchmark stopped (time limit or error)"
# a short run at those settings; resumable (rerun the same command to go on)
timeout 390 "$PY" -m caldec.cli.main mbrl run --env HalfCheetah-v5 --seeds 1 --trials 4 \
  --steps-per-trial 200 --device cuda --no-progress --out "$OUT/half-cheetah" || {
  echo "gpu_check: the run stopped (time limit or error); what finished is in $OUT/half-cheetah"
}
"$PY" - "$OUT" <<'PY'
import json, sys
from pathlib import Path
out = Path(sys.argv[1])
planning = out / "planning.json"
plan = json.loads(planning.read_text()) if planning.exists() else []
summary = {"planning": [{k: r[k] for k in ("task", "calibrated", "device", "seconds_per_step")}
                        for r in plan]}
runs = sorted((out / "half-cheetah" / "runs").glob("*/trials.json"))
summary["runs"] = {p.parent.name: [round(t["return"], 1) for t in json.loads(p.read_text())]
                   for p in runs}
(out / "summary.json").write_text(json.dumps(summary, indent=1))
print(json.dumps(summary, indent=1))
PY
