#!/usr/bin/env bash
# One prepared GPU benchmark run of `sparmodel bench` (issue 6). No network; < 8 minutes.
#
#   tools/bench_gpu.sh OUT_DIR
#
# Writes into OUT_DIR: gpu.txt (nvidia-smi card name, memory, driver), env.txt, fp32/ and
# bf16/ (bench.json, bench.md, bench.png), profile_largest.txt (module times and op table of the
# largest forward), log.txt. Scenes come from the real pipeline (synthetic shards -> Parquet
# -> graph cache) under OUT_DIR/data, or from $BENCH_SOURCE (a graph cache) when set.
# Environment: BENCH_RUNS, BENCH_BUDGET (s per cell) and BENCH_PRESET shorten a run (gpu_check.sh);
# BENCH_DEVICE=auto|cuda|cpu (cuda: fail in one line, exit 2, without a GPU).
# Uses the repository's .venv (or $PYTHON). Without a CUDA device it falls back to a short CPU
# run so the script itself can be checked anywhere (the result then says device cpu).
set -uo pipefail

source "$(dirname "${BASH_SOURCE[0]}")/gpu_env.sh"
gpu_env_init "$0 OUT_DIR" "$@"
DEVICE="$(pick_device "${BENCH_DEVICE:-auto}" BENCH_DEVICE)" || exit 2

{
    env_header
    "$PY" -c 'import torch, torch_geometric as pyg; print("torch", torch.__version__, "cuda", torch.version.cuda, "pyg", pyg.__version__); print("cuda_available", torch.cuda.is_available())'
} > "$OUT/env.txt" 2>&1

if [[ "$DEVICE" == "cuda" ]]; then
    nvidia-smi --query-gpu=name,memory.total,driver_version,clocks.max.sm --format=csv > "$OUT/gpu.txt" 2>&1
    nvidia-smi >> "$OUT/gpu.txt" 2>&1
    say "GPU: $(nvidia-smi --query-gpu=name --format=csv,noheader | head -1)"
    SIZES="1,2,4,32,80"; RUNS="${BENCH_RUNS:-200}"; WARMUP=20; BUDGET="${BENCH_BUDGET:-8}"; POOL=160
    VARIANTS="sparse,distance,equal_reach,dense,dense_all"; BF16_MEM=(--memory)
    ORT=(--no-onnxruntime)  # the onnxruntime row is a CPU row: see a CPU bench
else
    echo "no CUDA device: CPU fallback (short run)" > "$OUT/gpu.txt"
    say "no CUDA device, CPU fallback"
    SIZES="${BENCH_FALLBACK_SIZES:-1,2}"; RUNS=3; WARMUP=1; BUDGET=5; POOL="${BENCH_FALLBACK_POOL:-2}"
    VARIANTS="sparse,dense"; BF16_MEM=(--no-memory)
    ORT=(--onnxruntime)
fi

SOURCE="${BENCH_SOURCE:-synthetic}"
COMMON=(--device "$DEVICE" --scenes "$SIZES" --preset "${BENCH_PRESET:-paper}" --source "$SOURCE"
        --work "$OUT/data" --pool "$POOL")

say "fp32: all graph variants"
timeout 300 "$PY" -m sparmodel.bench "${COMMON[@]}" --out "$OUT/fp32" \
    --runs "$RUNS" --warmup "$WARMUP" --budget "$BUDGET" --dtype fp32 --variants "$VARIANTS" \
    "${ORT[@]}" >> "$LOG" 2>&1
RC_FP32=$?
say "fp32 exit $RC_FP32"

say "bf16: ours only (decoder in fp32)"
timeout 120 "$PY" -m sparmodel.bench "${COMMON[@]}" --out "$OUT/bf16" \
    --runs "$RUNS" --warmup "$WARMUP" --budget "$BUDGET" --dtype bf16 --variants sparse \
    --no-flops --no-onnxruntime "${BF16_MEM[@]}" >> "$LOG" 2>&1
RC_BF16=$?
say "bf16 exit $RC_BF16"

say "profile of the largest batch"
[[ -f "$OUT/fp32/bench.json" ]] && timeout 90 "$PY" - "$OUT" "$DEVICE" "${SIZES##*,}" > "$OUT/profile_largest.txt" 2>&1 <<'PYEOF'
import sys
from pathlib import Path

from scenegraph import collate, open_cache

from sparmodel import GraphBatch
from sparmodel.bench import ModelSpec, build_model, module_times, op_table

out, device, n = Path(sys.argv[1]), sys.argv[2], int(sys.argv[3])
import json

res = json.loads((out / "fp32" / "bench.json").read_text())
cache = open_cache(res["scenes"]["cache_dir"])
ids = res["scenes"]["selected_ids"][:n]
g = collate([cache.by_id(i) for i in ids])
model, _ = build_model(ModelSpec(preset="paper"), device)
batch = GraphBatch.from_graph(g, device)
print(f"{n} scenes: agents {batch.num_agents}, lanes {batch.num_lanes}, "
      + ", ".join(f"{k} {e.num_edges}" for k, e in batch.edges.items()))
for name, ms in module_times(model, batch, runs=10, depth=2).items():
    print(f"{ms:10.3f} ms  {name}")
print(op_table(model, batch, runs=5))
PYEOF
say "profile exit $? (see profile_largest.txt)"

{
    echo "device: $DEVICE"
    cat "$OUT/gpu.txt" | head -2
    for d in fp32 bf16; do
        if [[ -f "$OUT/$d/bench.md" ]]; then
            echo; echo "## $d"; cat "$OUT/$d/bench.md"
        fi
    done
} > "$OUT/summary.md"
say "done in $(( $(date +%s) - START )) s: $OUT/summary.md"
[[ $RC_FP32 -eq 0 ]]
