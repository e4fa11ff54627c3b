#!/usr/bin/env bash
# The GPU check: on a machine with an NVIDIA GPU and a CUDA build of torch, from a fresh checkout,
# in under 8 minutes: install what is missing, run the tests that need CUDA, and print `bench` for
# single-stream latency (one request at a time, per stage) and for batched poses/s (a server with 1
# and 16 clients), with the encoder plain and torch.compile'd. The container's GPU settings
# (docs/service.md, "On a GPU") are read off its last table.
#
#   tools/gpu_check.sh [OUT]                       # OUT defaults to $OUT, else gpu_check/
#
# Settings (environment):
#   PYTHON    the interpreter whose torch sees the GPU (default python3)
#   DEVICE    cuda (default); cpu runs the same steps on the CPU, which is how CI tests this script
#   DATA      a BOP split to bench on (default: a copy of the real YCB-V dev frames in
#             .gpu_data/ycbv_real_dev when present, else a small split rendered here)
#   MODEL     the bundle (default ycbv with the real frames, else default)
#   LIMIT     targets of the single-stream bench (default 40)
#   CLIENTS   server clients (default "1 16"); REQUESTS requests per client (default 8)
#   TESTS     pytest arguments (default: the CUDA tests and the stand-in device's)
#   COMPILE   1 (default) also benches the torch.compile'd encoder; 0 skips it
#   INSTALL   1 (default) installs the project's locked dependencies other than torch, from the
#             wheels in .whl/ where that folder exists (a machine with no network), else from the index
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-${OUT:-gpu_check}}
PYTHON=${PYTHON:-python3}
DEVICE=${DEVICE:-cuda}
LIMIT=${LIMIT:-40}
CLIENTS=${CLIENTS:-1 16}
REQUESTS=${REQUESTS:-8}
TESTS=${TESTS-tests/model/inference/test_cuda.py tests/model/inference/test_device_paths.py}
COMPILE=${COMPILE:-1}
INSTALL=${INSTALL:-1}
export PYTHONUNBUFFERED=1
mkdir -p "$OUT"
start=$SECONDS
step() { echo "== $1 ($((SECONDS - start)) s)"; }

if [ "$INSTALL" = 1 ]; then
    step "install"
    site=$(mktemp -d)
    if [ -d .whl ]; then
        "$PYTHON" -m pip install -q --no-index --no-deps --no-compile --target "$site" .whl/*.whl
    else
        # The machine's own torch stays: the lock's is the CPU build.
        grep -v '^torch==' requirements.lock > "$site/requirements.txt"
        "$PYTHON" -m pip install -q --target "$site" -r "$site/requirements.txt"
    fi
    export PYTHONPATH="$site${PYTHONPATH:+:$PYTHONPATH}"
fi
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"

step "device"
"$PYTHON" - "$DEVICE" <<'EOF' | tee "$OUT/device.txt"
import sys, torch
device = sys.argv[1]
if device.startswith("cuda"):
    if not torch.cuda.is_available():
        raise SystemExit(f"gpu_check: torch {torch.__version__} sees no CUDA device")
    p = torch.cuda.get_device_properties(0)
    print(f"torch {torch.__version__}, CUDA {torch.version.cuda}, {p.name}, {p.total_memory / 2**30:.0f} GiB, "
          f"{p.multi_processor_count} SMs")
else:
    print(f"torch {torch.__version__} on the CPU ({torch.get_num_threads()} threads)")
EOF

if [ -n "$TESTS" ]; then
    step "tests"
    # shellcheck disable=SC2086  # TESTS is a list of arguments
    "$PYTHON" -m pytest -q -p no:cacheprovider $TESTS 2>&1 | tee "$OUT/tests.log"
fi

if [ -z "${DATA:-}" ]; then
    if [ -d .gpu_data/ycbv_real_dev ]; then
        DATA=.gpu_data/ycbv_real_dev
        MODEL=${MODEL:-ycbv}
    else
        step "render a split"
        DATA="$OUT/data"
        "$PYTHON" -m particlepose.commands make-dataset --out "$DATA" --split test --images-per-object 2 --seed 5151 --overwrite \
            > "$OUT/make_dataset.log"
    fi
fi
MODEL=${MODEL:-default}

bench() {  # $1: a label; the rest: extra bench flags
    local label=$1
    shift
    step "bench $label"
    # shellcheck disable=SC2086  # CLIENTS is a list
    "$PYTHON" -m particlepose.commands bench --device "$DEVICE" --data "$DATA" --model "$MODEL" --out "$OUT/bench_$label" \
        --modes cache --compare-presets --limit "$LIMIT" --clients $CLIENTS --requests "$REQUESTS" "$@" \
        2>&1 | tee "$OUT/bench_$label.log"
}
bench plain
if [ "$COMPILE" = 1 ]; then
    bench compiled --compile
fi
step "done"
