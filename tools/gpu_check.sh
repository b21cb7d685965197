#!/usr/bin/env bash
# GPU smoke check for the day a GPU is lent (issue 15). No network; under 8 minutes on an H100.
#
#   tools/gpu_check.sh OUT_DIR              # CUDA when torch sees a GPU, else a short CPU run
#   GPU_CHECK_DEVICE=cpu tools/gpu_check.sh OUT_DIR   # force the CPU path (checks the script)
#   GPU_CHECK_DEVICE=cuda tools/gpu_check.sh OUT_DIR  # fail in one line (exit 2) without a GPU
#
# Steps (each logged with its exit code and seconds into OUT_DIR/summary.md):
#   1. card name, driver, torch/CUDA versions           -> gpu.txt, env.txt
#   2. synthetic WOMD-schema scenes -> graph caches      -> data/
#   3. 25 training steps with AMP (bf16, fp16 + GradScaler where bf16 is missing), a checkpoint,
#      --resume and 25 more steps (50 in all), TensorBoard on, --keep-best minFDE -> run/
#   4. host syncs of one forward pass on the device (torch.cuda sync debug mode) -> syncs.txt
#   5. sparmodel evaluate and predict on the device      -> eval.json, preds.parquet
#   6. sparmodel viz of one predicted scene, sparmodel export + ONNX check -> scene.png, export/
#   7. tools/bench_gpu.sh (its own CPU fallback without a GPU) -> bench/
# Exit code: 0 when every step passed, 1 otherwise (the summary says which failed).
set -uo pipefail

source "$(dirname "${BASH_SOURCE[0]}")/gpu_env.sh"
gpu_env_init "$0 OUT_DIR   (GPU_CHECK_DEVICE=cpu forces the short CPU run)" "$@"
SPAR=("$PY" -m sparmodel.cli)
SUMMARY="$OUT/summary.md"
FAILED=0
# step NAME TIMEOUT_S CMD...: run, log, record "| name | exit | seconds |"
step() {
    local name="$1" limit="$2"; shift 2
    local t0=$(date +%s)
    say "$name: $*"
    timeout "$limit" "$@" >> "$LOG" 2>&1
    local rc=$?
    local dt=$(( $(date +%s) - t0 ))
    [[ $rc -ne 0 ]] && FAILED=1
    echo "| $name | $rc | $dt |" >> "$OUT/steps.md"
    say "$name exit $rc in ${dt}s"
    return $rc
}
: > "$OUT/steps.md"

DEVICE="$(pick_device "${GPU_CHECK_DEVICE:-auto}" GPU_CHECK_DEVICE)" || exit 2
{
    env_header
    "$PY" -c 'import torch; print("torch", torch.__version__, "cuda", torch.version.cuda, "available", torch.cuda.is_available()); print("card", torch.cuda.get_device_name(0) if torch.cuda.is_available() else "none"); print("bf16", torch.cuda.is_available() and torch.cuda.is_bf16_supported())'
} > "$OUT/env.txt" 2>&1
if [[ "$DEVICE" == "cuda" ]]; then
    nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv > "$OUT/gpu.txt" 2>&1
    CARD="$(nvidia-smi --query-gpu=name --format=csv,noheader 2>/dev/null | head -1)"
    # 100 training scenes in batches of 4: 25 steps per epoch, paper preset
    TRAIN_SCENES=100; VAL_SCENES=16; PRESET=paper; BATCH=4; SYNTH=womd
else
    echo "no CUDA device (or GPU_CHECK_DEVICE=cpu): short CPU run" > "$OUT/gpu.txt"
    CARD="none (CPU: $(lscpu 2>/dev/null | sed -n 's/^Model name: *//p'))"
    TRAIN_SCENES=8; VAL_SCENES=4; PRESET=tiny; BATCH=4; SYNTH=small
fi
say "device $DEVICE, card: $CARD"

DATA="$OUT/data"
step data 240 "$PY" - "$DATA" "$TRAIN_SCENES" "$VAL_SCENES" "$SYNTH" <<'PYEOF'
import json, sys
from pathlib import Path

from scenegraph import GraphConfig, build_cache
from womd_io import SynthConfig, write_synthetic_shards

data, n_train, n_val, preset = Path(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
cfg = SynthConfig.preset(preset)
train = write_synthetic_shards(data / "train_raw", n_train, 4, seed=1, config=cfg)
val = write_synthetic_shards(data / "val_raw", n_val, 1, seed=2, config=cfg)
graph_cfg = GraphConfig.preset("paper")
paths = {
    "train_cache": str(build_cache(train[0].parent, data / "train_graphs", graph_cfg)),
    "val_cache": str(build_cache(val[0].parent, data / "val_graphs", graph_cfg)),
    "val_tfrecord": str(val[0]),
}
(data / "paths.json").write_text(json.dumps(paths))
print(paths)
PYEOF
path_of() { "$PY" -c "import json,sys; print(json.load(open('$DATA/paths.json'))[sys.argv[1]])" "$1"; }
TRAIN_CACHE="$(path_of train_cache)"; VAL_CACHE="$(path_of val_cache)"; VAL_DATA="$(path_of val_tfrecord)"

RUN="$OUT/run"
rm -rf "$RUN"
TRAIN=("${SPAR[@]}" train --cache "$TRAIN_CACHE" --val-cache "$VAL_CACHE" --out "$RUN"
       --preset "$PRESET" --mode-scores --epochs 2 --batch-scenes "$BATCH" --device "$DEVICE"
       --amp --workers 2 --no-progress --logger tensorboard --pictures 1 --keep-best minFDE)
step train_first_half 240 "${TRAIN[@]}" --stop-after 1
step train_resume 240 "${TRAIN[@]}" --resume

step syncs 120 "$PY" - "$RUN/last.pt" "$VAL_CACHE" "$DEVICE" "$OUT/syncs.txt" <<'PYEOF'
import sys, warnings
import torch
from scenegraph import collate, open_cache
from sparmodel import GraphBatch, load_model

ckpt, cache, device, out = sys.argv[1:5]
model, _ = load_model(ckpt, map_location=device)
graphs = open_cache(cache)
batch = GraphBatch.from_graph(collate([graphs[i] for i in range(min(4, len(graphs)))]), device)
lines = []
with torch.no_grad():
    model(batch)  # warm-up
    if device == "cuda":
        torch.cuda.synchronize()
        torch.cuda.set_sync_debug_mode("warn")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        out_ = model(batch)
    if device == "cuda":
        torch.cuda.set_sync_debug_mode("default")
        torch.cuda.synchronize()
    syncs = [str(w.message).splitlines()[0] for w in caught if "synchroniz" in str(w.message)]
lines.append(f"device {device}; forward of {batch.num_scenes} scenes; output {tuple(out_.trajectories.shape)}")
lines.append(f"host syncs in the forward pass: {len(syncs)}")
lines += sorted(set(syncs))
open(out, "w").write("\n".join(lines) + "\n")
print("\n".join(lines))
PYEOF

step evaluate 180 "${SPAR[@]}" evaluate "$RUN/last.pt" --cache "$VAL_CACHE" --data "$VAL_DATA" \
    --device "$DEVICE" --json "$OUT/eval.json"
step predict 180 "${SPAR[@]}" predict "$RUN/last.pt" --cache "$VAL_CACHE" --out "$OUT/preds.parquet" \
    --device "$DEVICE"
step viz 120 "${SPAR[@]}" viz --data "$VAL_DATA" --predictions "$OUT/preds.parquet" --out "$OUT/scene.png"
step export 180 "${SPAR[@]}" export "$RUN/best.pt" --out "$OUT/export" --onnx "$OUT/export/model.onnx"
step onnx_check 120 "$PY" - "$OUT/export" "$VAL_CACHE" <<'PYEOF'
import sys
import numpy as np
import torch
from scenegraph import open_cache
from sparmodel import GraphBatch, load_pretrained, onnx_session, run_onnx

folder, cache = sys.argv[1:3]
model = load_pretrained(folder)
session = onnx_session(f"{folder}/model.onnx")
batch = GraphBatch.from_graph(open_cache(cache)[0])
with torch.no_grad():
    ref = model(batch).trajectories.numpy()
diff = float(np.abs(run_onnx(session, batch)[0] - ref).max())
print(f"onnxruntime vs torch (CPU), max abs difference {diff:.2e} m")
sys.exit(0 if diff < 1e-4 else 1)
PYEOF

if [[ "$DEVICE" == "cuda" ]]; then
    # shortened (100 runs, 4 s per cell) to keep the whole check under 8 minutes
    step bench_gpu 300 env BENCH_DEVICE=cuda BENCH_RUNS=100 BENCH_BUDGET=4 tools/bench_gpu.sh "$OUT/bench"
else
    step bench_gpu 600 env BENCH_DEVICE=cpu BENCH_FALLBACK_SIZES=1 BENCH_FALLBACK_POOL=1 BENCH_PRESET=tiny \
        tools/bench_gpu.sh "$OUT/bench"
fi

{
    echo "# GPU check"
    echo
    echo "- device: $DEVICE; card: $CARD"
    echo "- $(grep '^torch' "$OUT/env.txt" | head -1)"
    echo "- total: $(( $(date +%s) - START )) s; result: $([[ $FAILED -eq 0 ]] && echo PASS || echo FAIL)"
    echo
    echo "| step | exit | seconds |"
    echo "|---|---:|---:|"
    cat "$OUT/steps.md"
    echo
    echo "## Training (metrics.jsonl)"
    echo
    [[ -f "$RUN/metrics.jsonl" ]] && sed 's/^/    /' "$RUN/metrics.jsonl"
    [[ -f "$RUN/best.json" ]] && echo && echo "best: $(cat "$RUN/best.json")"
    echo
    echo "## Host syncs"
    echo
    [[ -f "$OUT/syncs.txt" ]] && sed 's/^/    /' "$OUT/syncs.txt"
    echo
    echo "## Evaluate"
    echo
    [[ -f "$OUT/eval.json" ]] && "$PY" -c "import json; d=json.load(open('$OUT/eval.json')); print(json.dumps(d.get('average', d), indent=1)[:1500])" | sed 's/^/    /'
    echo
    echo "## Bench"
    echo
    [[ -f "$OUT/bench/summary.md" ]] && cat "$OUT/bench/summary.md"
} > "$SUMMARY" 2>&1
say "done: $SUMMARY ($([[ $FAILED -eq 0 ]] && echo PASS || echo FAIL))"
exit $FAILED
