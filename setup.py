"""pdmssd install: the Python package plus ONE compiled extension, pdmssd.ops._ext.

    pip install -e .                       # C++ CPU kernels (+ CUDA kernels when torch has CUDA, nvcc and a GPU)
    FORCE_CUDA=1 TORCH_CUDA_ARCH_LIST="8.0;8.6;9.0" pip install -e .   # CUDA kernels without a GPU present
    FORCE_CUDA=0 pip install -e .          # never build CUDA kernels
    PDMSSD_NO_EXT=1 pip install -e .       # no extension at all: pdmssd.ops runs its pure-torch ops

A failing extension build fails the install (visibly); PDMSSD_NO_EXT=1 is the explicit way to skip it.
The CPU kernels are built with -ffp-contract=off (no fused multiply-add: FPS / ball query must reproduce
the exact float sequence of the torch path) and without -march=native, so binaries are portable.
"""
import glob
import os
import re
import sys
import sysconfig

from setuptools import find_packages, setup

ROOT = os.path.dirname(os.path.abspath(__file__))
REQUIRES = ['torch>=2.1', 'numpy', 'scipy', 'pyyaml', 'easydict', 'numba', 'scikit-image', 'tensorboardX',
            'tqdm', 'matplotlib', 'threadpoolctl']


def _want_cuda(torch, cuda_home):
    force = os.environ.get('FORCE_CUDA', '').strip()
    if force == '0':
        return False
    if force == '1':
        if torch.version.cuda is None:
            sys.exit(f'FORCE_CUDA=1 but torch {torch.__version__} is a CPU-only build: install a CUDA build of torch')
        if cuda_home is None:
            sys.exit('FORCE_CUDA=1 but no CUDA toolkit (nvcc) was found: set CUDA_HOME')
        return True
    return torch.version.cuda is not None and cuda_home is not None and torch.cuda.is_available()


def _arch_list(cpp_extension):
    """'sm_80;sm_90;compute_90' from the -gencode flags torch will use (honours TORCH_CUDA_ARCH_LIST)."""
    try:
        flags = ' '.join(cpp_extension._get_cuda_arch_flags())  # a private torch helper: it may move
    except Exception:  # noqa: BLE001 - only used to label the build and the arch check
        return ''
    return ';'.join(sorted(set(re.findall(r'code=\[?((?:sm|compute)_\d+)', flags)) |
                           set(re.findall(r',((?:sm|compute)_\d+)\]', flags))))


def _extensions():
    if os.environ.get('PDMSSD_NO_EXT', '') == '1':
        print('pdmssd: PDMSSD_NO_EXT=1, not building pdmssd.ops._ext (pure-torch ops will be used)')
        return [], {}
    try:
        import torch
    except ImportError:
        # pip's isolated build environment hides the installed torch. The extension must be compiled
        # against the torch that will load it, i.e. the one of the target environment: use that.
        sys.path.append(sysconfig.get_paths()['purelib'])
        import torch
    from torch.utils import cpp_extension

    cuda = _want_cuda(torch, cpp_extension.CUDA_HOME)
    sources = sorted(glob.glob(os.path.join('csrc', '*.cpp')))
    gen = os.path.join(ROOT, 'build', 'pdmssd_generated')
    os.makedirs(gen, exist_ok=True)
    archs = _arch_list(cpp_extension) if cuda else ''
    with open(os.path.join(gen, 'pdmssd_build_info.h'), 'w') as fh:
        fh.write(f'#pragma once\n#define PDMSSD_CUDA_ARCHS "{archs}"\n')
    cxx = ['-O3', '-std=c++20', '-ffp-contract=off']  # torch >= 2.13 headers need C++20
    link = []
    if sys.platform.startswith('linux'):
        cxx.append('-fopenmp')  # at::parallel_for is OpenMP-backed; resolves to torch's own libgomp at load
        link.append('-fopenmp')
    args = dict(name='pdmssd.ops._ext', include_dirs=[os.path.join(ROOT, 'csrc'), gen],
                extra_link_args=link)
    if cuda:
        sources += sorted(glob.glob(os.path.join('csrc', 'cuda', '*.cu')))
        nvcc = ['-O3', '--fmad=false']  # --fmad=false: same arithmetic as the CPU kernels; torch adds -std=c++20
        ext = cpp_extension.CUDAExtension(sources=sources, define_macros=[('PDMSSD_WITH_CUDA', None)],
                                          extra_compile_args={'cxx': cxx, 'nvcc': nvcc}, **args)
        print(f'pdmssd: building pdmssd.ops._ext with CUDA kernels for {archs}')
    else:
        ext = cpp_extension.CppExtension(sources=sources, extra_compile_args={'cxx': cxx}, **args)
        print('pdmssd: building pdmssd.ops._ext (C++ CPU kernels only)')
    build_ext = cpp_extension.BuildExtension.with_options(use_ninja=bool(os.environ.get('PDMSSD_NINJA')))
    return [ext], {'build_ext': build_ext}


ext_modules, cmdclass = _extensions()

setup(
    name='pdmssd',
    version='0.1.0',
    description='PDM-SSD / IA-SSD point-based LiDAR 3D detection in PyTorch (CPU and GPU)',
    packages=find_packages(include=['pdmssd', 'pdmssd.*']),
    python_requires='>=3.9',
    install_requires=REQUIRES,
    # ninja: tests JIT-compile the CUDA emulation and the fake CUDA runtime of tests/cuda_emu.py
    extras_require={'open3d': ['open3d'], 'test': ['pytest', 'ninja']},
    ext_modules=ext_modules,
    cmdclass=cmdclass,
    zip_safe=False,
)
