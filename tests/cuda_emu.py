"""Test support for GPU readiness without a GPU (docs/ops.md, "CUDA code on a machine without a GPU").

* :func:`emu_ext`: the CUDA kernels of csrc/cuda (the very ``.cu`` files) compiled as host C++ against the
  emulation layer csrc/cuda/emu (tests/test_cuda_emu.py);
* :func:`fake_cuda_env`: the environment of a process in which FakeTensors on device 'cuda' also run autograd
  in a CPU-only torch build (csrc/cuda/emu/fake_cuda_runtime.cpp; tests/test_fake_cuda.py).

Both are JIT-compiled once with ``torch.utils.cpp_extension.load`` into ``build/cuda_emu`` (or
``PDMSSD_EMU_BUILD_DIR``); ninja rebuilds only what changed, so later runs load in about a second.
"""
import os
import sys

import torch

REPO_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CSRC = os.path.join(REPO_ROOT, 'csrc')
EMU = os.path.join(CSRC, 'cuda', 'emu')
KERNEL_SOURCES = sorted(os.path.join(CSRC, 'cuda', f) for f in os.listdir(os.path.join(CSRC, 'cuda'))
                        if f.endswith('.cu'))


def build_dir(name):
    root = os.environ.get('PDMSSD_EMU_BUILD_DIR', os.path.join(REPO_ROOT, 'build', 'cuda_emu'))
    path = os.path.join(root, name)
    os.makedirs(path, exist_ok=True)
    return path


def _load(name, sources, **kwargs):
    from torch.utils import cpp_extension
    # ninja may come from the `ninja` wheel of this venv, whose bin folder is not necessarily on PATH
    bin_dir = os.path.dirname(sys.executable)
    if bin_dir not in os.environ.get('PATH', '').split(os.pathsep):
        os.environ['PATH'] = bin_dir + os.pathsep + os.environ.get('PATH', '')
    return cpp_extension.load(name, sources, build_directory=build_dir(name), verbose=False, **kwargs)


def emu_ext():
    """The emulated CUDA kernels as a module with the names of ``pdmssd.ops._ext`` (CPU tensors in and out)."""
    # -x c++: the .cu files are host C++ here; PDMSSD_CUDA_EMU selects the emulated kernel launch; the shim
    # folder shadows the CUDA-only headers the .cu files include (c10/cuda/*, ATen/cuda/Atomic.cuh). -O1: the
    # emulated kernels' time goes to switching fibers, -O2 only lengthens the build.
    flags = ['-O1', '-std=c++20', '-ffp-contract=off', '-x', 'c++', '-DPDMSSD_CUDA_EMU', '-DPDMSSD_WITH_CUDA']
    return _load('pdmssd_cuda_emu', KERNEL_SOURCES + [os.path.join(EMU, 'cuda_emu.cpp'),
                                                      os.path.join(EMU, 'emu_bindings.cpp')],
                 extra_cflags=flags, extra_include_paths=[os.path.join(EMU, 'shim'), EMU, CSRC], with_cuda=False)


def fake_cuda_runtime():
    """Path of the library that gives a CPU-only torch build autograd on fake 'cuda' tensors, or None when this
    torch has CUDA (it needs none)."""
    if torch.version.cuda is not None:
        return None
    _load('pdmssd_fake_cuda_runtime', [os.path.join(EMU, 'fake_cuda_runtime.cpp')], is_python_module=False,
          extra_cflags=['-O1', '-std=c++20'], with_cuda=False)
    return os.path.join(build_dir('pdmssd_fake_cuda_runtime'), 'pdmssd_fake_cuda_runtime.so')


def fake_cuda_env():
    """os.environ plus LD_PRELOAD of :func:`fake_cuda_runtime` (torch reads the CUDA hooks early in ``import
    torch``, so the library must be in the process before that)."""
    env = dict(os.environ)
    lib = fake_cuda_runtime()
    if lib is not None:
        torch_lib = os.path.join(os.path.dirname(torch.__file__), 'lib')
        env['LD_LIBRARY_PATH'] = os.pathsep.join(filter(None, [torch_lib, env.get('LD_LIBRARY_PATH')]))
        env['LD_PRELOAD'] = os.pathsep.join(filter(None, [lib, env.get('LD_PRELOAD')]))
    env['PYTHONPATH'] = os.pathsep.join(filter(None, [REPO_ROOT, os.path.join(REPO_ROOT, 'tests'),
                                                      env.get('PYTHONPATH')]))
    return env
