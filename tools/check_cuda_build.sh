#!/usr/bin/env bash
# Compile-check the CUDA kernels of pdmssd.ops._ext on a machine without a GPU.
#
#   tools/check_cuda_build.sh            # venv /tmp/cuda_venv, torch 2.14.1 (CUDA build), archs "8.0;9.0"
#   CUDA_VENV=/path TORCH_VERSION=2.14.1 TORCH_CUDA_ARCH_LIST="8.6" tools/check_cuda_build.sh
#
# The venv lives outside the repository (the CUDA torch is ~5.5 GB). The build runs in a temporary copy of
# the repository, so the CPU-only .so of the working tree is never overwritten. Exit status 0 means: the
# extension compiled with nvcc for every requested arch, it imports under the CUDA torch, reports its CUDA
# kernels, and its CPU ops agree with the pure-torch ops there. Kernels are compiled, not run (no GPU).
set -euo pipefail

REPO=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
VENV=${CUDA_VENV:-/tmp/cuda_venv}
TORCH_VERSION=${TORCH_VERSION:-2.14.1}
ARCHS=${TORCH_CUDA_ARCH_LIST:-"8.0;9.0"}

say() { printf '[check_cuda_build] %s\n' "$*"; }

if ! command -v nvcc >/dev/null 2>&1 && [ -z "${CUDA_HOME:-}" ]; then
  say "FAIL: nvcc not found (install the CUDA toolkit or set CUDA_HOME)"; exit 1
fi
# torch guesses CUDA_HOME from the nvcc on PATH (/usr/local/bin/nvcc -> /usr/local, which has no lib64):
# point it at the toolkit that holds the runtime library instead.
if [ -z "${CUDA_HOME:-}" ]; then
  for cand in "$(dirname "$(dirname "$(readlink -f "$(command -v nvcc)")")")" /usr/local/cuda; do
    if [ -e "$cand/lib64/libcudart.so" ] || [ -e "$cand/lib/libcudart.so" ]; then export CUDA_HOME="$cand"; break; fi
  done
fi
say "CUDA_HOME=${CUDA_HOME:-<torch default>}"
[ -x "$VENV/bin/python" ] || { say "creating venv $VENV"; python3 -m venv "$VENV"; }
if ! "$VENV/bin/python" -c "import torch, sys; sys.exit(0 if torch.__version__.startswith('$TORCH_VERSION') else 1)" \
     2>/dev/null; then
  say "installing torch==$TORCH_VERSION into $VENV (several GB, takes a while)"
  "$VENV/bin/pip" install -q "torch==$TORCH_VERSION" numpy setuptools wheel
fi
"$VENV/bin/python" -c "import setuptools, numpy" 2>/dev/null || "$VENV/bin/pip" install -q numpy setuptools wheel
say "torch: $("$VENV/bin/python" -c 'import torch; print(torch.__version__, "CUDA", torch.version.cuda)')"
say "nvcc:  $(nvcc --version | tail -n 2 | head -n 1)"

# A minimal CUDA toolkit (nvcc + runtime only) lacks the cuBLAS/cuSPARSE headers that some torch headers
# include; torch's pip CUDA wheels ship them: add those include folders to nvcc's search path.
NV_INC=$("$VENV/bin/python" -c "
import glob, os, site
dirs = {os.path.dirname(h) for sp in site.getsitepackages()
        for h in glob.glob(os.path.join(sp, 'nvidia', '*', 'include', '*.h'))}
print(' '.join('-I' + d for d in sorted(dirs)))")
export NVCC_APPEND_FLAGS="${NVCC_APPEND_FLAGS:-} $NV_INC"

WORK=$(mktemp -d /tmp/pdmssd_cuda_build.XXXXXX)
trap 'rm -rf "$WORK"' EXIT
# Sources only: no compiled objects of the working tree travel into the copy.
tar -C "$REPO" --exclude='*.so' --exclude='build' --exclude='*.egg-info' --exclude='__pycache__' \
    -cf - setup.py csrc pdmssd | tar -C "$WORK" -xf -
say "building in $WORK with FORCE_CUDA=1 TORCH_CUDA_ARCH_LIST=\"$ARCHS\""
(cd "$WORK" && FORCE_CUDA=1 TORCH_CUDA_ARCH_LIST="$ARCHS" \
   "$VENV/bin/python" setup.py -q build_ext --inplace -j "${MAX_JOBS:-2}") > "$WORK/build.log" 2>&1 || {
  tail -n 60 "$WORK/build.log"; say "FAIL: the CUDA build failed (log above)"; exit 1; }
grep -E '^pdmssd:' "$WORK/build.log" || true

SO=$(ls "$WORK"/pdmssd/ops/_ext*.so)
say "built $(basename "$SO") ($(du -h "$SO" | cut -f1))"
readelf -S "$SO" | grep -q '.nv_fatbin' || { say "FAIL: no .nv_fatbin section (no device code)"; exit 1; }
for k in fps_kernel ball_query_kernel gather_fwd_kernel gather_bwd_kernel points_in_boxes_kernel; do
  n=$(nm -C "$SO" | grep -c "$k" || true)
  [ "$n" -gt 0 ] || { say "FAIL: kernel $k not in the binary"; exit 1; }
  say "kernel $k: $n host stubs"
done

cd "$WORK"
PYTHONPATH="$WORK" "$VENV/bin/python" - "$ARCHS" <<'EOF'
import sys
import torch
from pdmssd.ops import _ext
import pdmssd.ops as ops

want = {'sm_' + a.replace('.', '').replace('+PTX', '') for a in sys.argv[1].replace(' ', ';').split(';') if a}
have = set(_ext.cuda_arch_list().split(';'))
print(f'[check_cuda_build] has_cuda={_ext.has_cuda()} archs={_ext.cuda_arch_list()} ops={_ext.cuda_ops()}')
assert _ext.has_cuda(), 'extension reports no CUDA kernels'
assert want <= have, f'requested archs {sorted(want)} missing from {sorted(have)}'
# No GPU here: check that the CPU kernels of this CUDA build still agree with the torch path.
g = torch.Generator().manual_seed(0)
x = torch.rand(2, 3000, 3, generator=g) * torch.tensor([40.0, 40.0, 3.0])
for be in ('ext', 'torch'):
    with ops.use_backend(be):
        r = (ops.furthest_point_sample(x, 500), ops.ball_query(1.5, 16, x, x[:, :300], return_count=True))
    if be == 'ext':
        ref = r
assert torch.equal(ref[0], r[0]) and torch.equal(ref[1][0], r[1][0]) and torch.equal(ref[1][1], r[1][1])
print(f'[check_cuda_build] CPU ops of the CUDA build agree with torch {torch.__version__}; cuda available: '
      f'{torch.cuda.is_available()} (kernels compile-checked, not run)')
EOF
say "OK"
