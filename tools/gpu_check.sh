#!/usr/bin/env bash
# One-stop GPU check (under 8 min on one H100): build the CUDA kernels, compare every op with the CPU kernels, run
# the GPU-readiness suites (models on fake CUDA tensors, the CUDA kernels emulated on the CPU; they need no GPU and
# run alongside), time the full-size IA-SSD, PDM-SSD(A) and PDM-SSD(J) at batch 1 and 16 on 16384-point frames
# (FPS beside the paper's), run one AMP training step per model, print one summary table.
#
#   tools/gpu_check.sh                        # python of ./.venv (or PDMSSD_PYTHON / python3), archs of the GPU
#   PDMSSD_PYTHON=/path/venv/bin/python TORCH_CUDA_ARCH_LIST="9.0" tools/gpu_check.sh
#   GPU_CHECK_QUICK=1 tools/gpu_check.sh      # fewer timed runs
#
# The extension is built with FORCE_CUDA=1 in a temporary copy of the sources, so the working tree's .so is left
# alone; the op tests (tests/test_ops_cuda.py) and the timings import that copy. Without a CUDA torch, a GPU or
# nvcc it prints "SKIP: <why>" and exits 0. Exit status 1 means a check failed (see the table).
set -uo pipefail

REPO=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
PY=${PDMSSD_PYTHON:-}
if [ -z "$PY" ]; then
  if [ -x "$REPO/.venv/bin/python" ]; then PY="$REPO/.venv/bin/python"; else PY=$(command -v python3 || true); fi
fi
say() { printf '[gpu_check] %s\n' "$*"; }
skip() { say "SKIP: $*"; exit 0; }

[ -n "$PY" ] && [ -x "$PY" ] || skip "no python found (set PDMSSD_PYTHON)"
reason=$("$PY" - <<'EOF' 2>&1
try:
    import torch
except Exception as err:
    print(f'torch does not import: {err}')
else:
    if torch.version.cuda is None:
        print(f'torch {torch.__version__} is a CPU-only build')
    elif not torch.cuda.is_available():
        print(f'torch {torch.__version__} (CUDA {torch.version.cuda}) sees no GPU')
EOF
)
[ -z "$reason" ] || skip "$reason"
if ! command -v nvcc >/dev/null 2>&1 && [ -z "${CUDA_HOME:-}" ]; then
  skip "no CUDA toolkit (nvcc not on PATH and CUDA_HOME unset)"
fi
if [ -z "${CUDA_HOME:-}" ]; then  # the toolkit that holds the runtime library, not /usr/local for /usr/local/bin/nvcc
  for cand in "$(dirname "$(dirname "$(readlink -f "$(command -v nvcc)")")")" /usr/local/cuda; do
    if [ -e "$cand/lib64/libcudart.so" ] || [ -e "$cand/lib/libcudart.so" ]; then export CUDA_HOME="$cand"; break; fi
  done
fi
ARCHS=${TORCH_CUDA_ARCH_LIST:-$("$PY" -c "import torch; print('%d.%d' % torch.cuda.get_device_capability(0))")}
QUICK=${GPU_CHECK_QUICK:-0}

WORK=$(mktemp -d /tmp/pdmssd_gpu_check.XXXXXX)
SUITES_PID=
trap '[ -n "$SUITES_PID" ] && kill "$SUITES_PID" 2>/dev/null; rm -rf "$WORK"' EXIT
ROWS="$WORK/rows.tsv"
row() { printf '%s\t%s\t%s\n' "$1" "$2" "$3" >> "$ROWS"; }
copy_sources() {  # the sources only: no compiled objects of the working tree
  mkdir -p "$1"
  tar -C "$REPO" --exclude='*.so' --exclude='build' --exclude='*.egg-info' --exclude='__pycache__' \
      -cf - setup.py csrc pdmssd tests benchmarks tools cfgs model_zoo | tar -C "$1" -xf -
}
copy_sources "$WORK"
# The GPU-readiness suites run on the CPU from a copy of their own (the build below writes into $WORK meanwhile);
# they import the ops without the compiled extension there and compare the emulated kernels with the torch ops.
# Time limits: suites 280 s alongside build 210 s + op tests 90 s, then models 150 s: 7.5 min at the very worst.
copy_sources "$WORK/suites"
t_suites=$SECONDS
(cd "$WORK/suites" && PYTHONPATH="$WORK/suites" exec timeout 280 "$PY" -m pytest -q -p no:cacheprovider \
   tests/test_fake_cuda.py tests/test_cuda_emu.py -rs > "$WORK/suites.log" 2>&1) &
SUITES_PID=$!

say "python $PY; torch $("$PY" -c 'import torch; print(torch.__version__, "CUDA", torch.version.cuda, torch.cuda.get_device_name(0))')"
say "building with FORCE_CUDA=1 TORCH_CUDA_ARCH_LIST=\"$ARCHS\" in $WORK (CUDA_HOME=${CUDA_HOME:-torch default})"
t0=$SECONDS
if (cd "$WORK" && FORCE_CUDA=1 TORCH_CUDA_ARCH_LIST="$ARCHS" MAX_JOBS=${MAX_JOBS:-8} \
      timeout 210 "$PY" setup.py -q build_ext --inplace -j "${MAX_JOBS:-8}") > "$WORK/build.log" 2>&1; then
  row "CUDA build" "ok" "archs $ARCHS, $((SECONDS - t0)) s"
else
  tail -n 40 "$WORK/build.log"
  row "CUDA build" "FAIL" "see the log above ($((SECONDS - t0)) s)"
  "$PY" "$WORK/tools/gpu_check.py" --summary-in "$ROWS" --configs   # table only
  exit 1
fi

cd "$WORK"
export PYTHONPATH="$WORK"
where=$("$PY" -c "import pdmssd, os; print(os.path.dirname(pdmssd.__file__))")
[ "$where" = "$WORK/pdmssd" ] || { say "FAIL: python imports pdmssd from $where, not the build in $WORK"; exit 1; }
"$PY" -c "from pdmssd.ops import _ext; assert _ext.has_cuda(); print('[gpu_check] kernels:', _ext.cuda_ops(), 'archs', _ext.cuda_arch_list())" \
  || { row "CUDA kernels" "FAIL" "the built extension reports no CUDA kernels"; }

t0=$SECONDS
timeout 90 "$PY" -m pytest -q -p no:cacheprovider tests/test_ops_cuda.py -rs 2>&1 | tee "$WORK/ops.log" | tail -n 25
summary=$(grep -E '[0-9]+ (passed|failed|skipped|error)' "$WORK/ops.log" | tail -n 1)
if grep -qE '[0-9]+ (failed|error)' <<<"$summary" || ! grep -q 'passed' <<<"$summary"; then
  row "op equality CUDA vs CPU" "FAIL" "${summary:-no result} ($((SECONDS - t0)) s)"
else
  row "op equality CUDA vs CPU" "ok" "$summary ($((SECONDS - t0)) s)"
fi

wait "$SUITES_PID"
SUITES_PID=
tail -n 5 "$WORK/suites.log"
summary=$(grep -E '[0-9]+ (passed|failed|skipped|error)' "$WORK/suites.log" | tail -n 1)
if grep -qE '[0-9]+ (failed|error)' <<<"$summary" || ! grep -q 'passed' <<<"$summary"; then
  tail -n 40 "$WORK/suites.log"
  row "fake CUDA + emulated kernels (CPU)" "FAIL" "${summary:-no result} ($((SECONDS - t_suites)) s)"
else
  row "fake CUDA + emulated kernels (CPU)" "ok" "$summary ($((SECONDS - t_suites)) s)"
fi

if [ "$QUICK" = 1 ]; then EXTRA=(--repeats 5 --warmup 2); else EXTRA=(); fi
timeout 150 "$PY" tools/gpu_check.py --summary-in "$ROWS" --out "$WORK/summary.txt" "${EXTRA[@]}"
status=$?
[ -f "$WORK/summary.txt" ] && cp "$WORK/summary.txt" "${GPU_CHECK_OUT:-/tmp/gpu_check_summary.txt}"
exit $status
