#!/usr/bin/env bash
# The GPU path checked in one short script (issue 22): at most ~8 minutes on one GPU, builds
# nothing. It runs, writing everything under $OUT (or the folder given):
#   1. benches/gpu.py: the loop's train_step under fp32 / bf16 / fp16 at batch 2 and 8 on
#      real-size clouds, the loader (8 workers, pinned memory, 30 batches), the MPC's Rust round
#      trip against its torch twin at 20 / 50 / 100 vehicles            -> gpu.md, gpu.log
#   2. a 2-step `riskmm train --config paper` (1 + 1 steps) under bf16 on a synthetic set
#      (history 5, as the paper config needs)                           -> train.log, log.jsonl
#   3. nvidia-smi, torch's view of the device                           -> env.txt
# The extension comes from the abi3 wheel in dist/ (tools/build_wheels.sh; carry it) or from a
# prebuilt python/riskmm/_core*.so; other missing wheels (pypcd4, ...) from .whl/ if carried.
#
# Usage: tools/gpu_check.sh [--dry-run] [OUT_DIR]
#   --dry-run: the same steps on the CPU with the demo config and tiny sizes (CI, < 2 minutes).
set -euo pipefail
repo=$(cd "$(dirname "$0")/.." && pwd)
dry=0
if [[ ${1:-} == "--dry-run" ]]; then
    dry=1
    shift
fi
out=${1:-${OUT:-$repo/runs/gpu_check}}
mkdir -p "$out"
export PYTHONUNBUFFERED=1 OMP_WAIT_POLICY=PASSIVE PIP_DISABLE_PIP_VERSION_CHECK=1
py=${PYTHON:-python3}
t_start=$(date +%s)
say() { echo "[gpu_check $(($(date +%s) - t_start)) s] $*" | tee -a "$out/steps.txt"; }

# --- the package, without building anything
site="$out/.site"
if "$py" -c 'import riskmm._core' 2>/dev/null; then
    say "riskmm already importable: $("$py" -c 'import riskmm; print(riskmm.__file__)')"
else
    shopt -s nullglob
    wheels=("$repo"/dist/riskmm-*.whl)
    extra=("$repo"/.whl/*.whl)
    so=("$repo"/python/riskmm/_core*.so)
    shopt -u nullglob
    if [[ ${#extra[@]} -gt 0 ]]; then
        "$py" -m pip install -q --no-index --no-deps --target "$site" "${extra[@]}"
    fi
    if [[ ${#wheels[@]} -gt 0 ]]; then
        "$py" -m pip install -q --no-index --no-deps --target "$site" "${wheels[0]}"
        say "installed ${wheels[0]##*/} into $site"
        export PYTHONPATH="$site${PYTHONPATH:+:$PYTHONPATH}"
    elif [[ ${#so[@]} -gt 0 ]]; then
        export PYTHONPATH="$repo/python:$site${PYTHONPATH:+:$PYTHONPATH}"
        say "using the prebuilt ${so[0]##*/}"
    else
        echo "gpu_check: no dist/riskmm-*.whl and no python/riskmm/_core*.so: build the wheel" \
            "with tools/build_wheels.sh (this script builds nothing)" >&2
        exit 2
    fi
fi
"$py" - >"$out/env.txt" 2>&1 <<'EOF' || true
import torch, riskmm
print("riskmm", riskmm.__version__, riskmm.__file__)
print("torch", torch.__version__, "cuda", torch.cuda.is_available())
if torch.cuda.is_available():
    print(torch.cuda.get_device_name(0), torch.cuda.get_device_properties(0))
EOF
command -v nvidia-smi >/dev/null && nvidia-smi >>"$out/env.txt" 2>&1 || true

# --- 1. benches/gpu.py
if [[ $dry -eq 1 ]]; then
    args=(--device cpu --steps 2 --warmup 1)
else
    args=(--no-write)
fi
say "benches/gpu.py ${args[*]}"
"$py" "$repo/benches/gpu.py" "${args[@]}" --out-md "$out/gpu.md" >"$out/gpu.log" 2>&1 ||
    { say "benches/gpu.py FAILED (see gpu.log)"; tail -20 "$out/gpu.log" >&2; exit 1; }

# --- 2. a 2-step paper-config training run under bf16
data="$out/.data"
if [[ $dry -eq 1 ]]; then
    synth=(--scenes 1 --beams 8 --azimuths 128 --duration 4.5)
    train=(--config demo --device cpu)
else
    synth=(--scenes 1 --beams 64 --azimuths 2048 --duration 4.5)
    train=(--config paper)
fi
say "riskmm synth ${synth[*]}"
"$py" -m riskmm synth --out "$data" --overwrite --seed 0 --split 1 0 0 "${synth[@]}" \
    --no-progress >"$out/synth.log" 2>&1 ||
    { say "synth FAILED (see synth.log)"; tail -20 "$out/synth.log" >&2; exit 1; }
say "riskmm train ${train[*]} under bf16, 1 + 1 steps"
"$py" -m riskmm train "${train[@]}" --data "$data" --out "$out/.run" --no-progress --set \
    train.precision=bf16 train.steps_stage1=1 train.steps_stage2=1 train.batch_size=1 \
    data.require_full_future=false >"$out/train.log" 2>&1 ||
    { say "train FAILED (see train.log)"; tail -20 "$out/train.log" >&2; exit 1; }
cp "$out/.run/log.jsonl" "$out/log.jsonl"
rm -rf "$data" "$site"
say "PASS (everything under $out)"
