# shellcheck shell=bash
# The preamble shared by tools/gpu_check.sh and tools/bench_gpu.sh; sourced, not run:
#
#   source "$(dirname "${BASH_SOURCE[0]}")/gpu_env.sh"
#   gpu_env_init "$0 OUT_DIR" "$@"      # one OUT_DIR argument, else usage and exit 2
#   DEVICE="$(pick_device "${X_DEVICE:-auto}" X_DEVICE)" || exit 2
#
# gpu_env_init sets OUT (absolute, created), REPO (and cd there), PY (the repository's .venv
# python or $PYTHON; exit 2 in one line when missing), LOG (OUT/log.txt, emptied), START, and
# exports PYTHONWARNINGS=ignore. say MSG logs "[Ns] MSG" to stdout and LOG. env_header prints
# the date, git revision and CPU for env.txt.

gpu_env_init() {
    local usage="$1"
    shift
    if [[ $# -ne 1 ]]; then
        echo "usage: $usage" >&2
        exit 2
    fi
    OUT="$1"
    if ! mkdir -p "$OUT" 2>/dev/null; then
        echo "cannot create the output folder $OUT" >&2
        exit 2
    fi
    OUT="$(cd "$OUT" && pwd)"
    REPO="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
    cd "$REPO" || exit 2
    PY="${PYTHON:-$REPO/.venv/bin/python}"
    if [[ ! -x "$PY" ]]; then
        echo "no python at $PY (run 'uv sync' first or set PYTHON)" >&2
        exit 2
    fi
    export PYTHONWARNINGS=ignore
    LOG="$OUT/log.txt"
    : > "$LOG"
    START=$(date +%s)
}

say() { echo "[$(( $(date +%s) - START ))s] $*" | tee -a "$LOG"; }

# a GPU that nvidia-smi answers for and torch can use
cuda_usable() {
    command -v nvidia-smi >/dev/null 2>&1 && nvidia-smi >/dev/null 2>&1 \
        && "$PY" -c 'import sys, torch; sys.exit(0 if torch.cuda.is_available() else 1)' 2>/dev/null
}

# pick_device auto|cuda|cpu VARIABLE: prints the device; "cuda" without a usable GPU, or another
# word, fails with one line naming VARIABLE (return 2)
pick_device() {
    case "$1" in
        cpu) echo cpu ;;
        auto) if cuda_usable; then echo cuda; else echo cpu; fi ;;
        cuda)
            if cuda_usable; then
                echo cuda
            else
                echo "$2=cuda but no usable CUDA device (nvidia-smi and torch.cuda)" >&2
                return 2
            fi
            ;;
        *)
            echo "$2 must be auto, cuda or cpu, got '$1'" >&2
            return 2
            ;;
    esac
}

env_header() {
    echo "date_utc: $(date -u +%Y-%m-%dT%H:%M:%SZ)"
    echo "git: $(git rev-parse --short HEAD 2>/dev/null || echo unknown) $(git status --porcelain 2>/dev/null | wc -l) changed files"
    echo "cpu: $(lscpu 2>/dev/null | sed -n 's/^Model name: *//p')"
}
