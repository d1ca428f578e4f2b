// Test support only (tests/test_fake_cuda.py): lets a CPU-only torch build run autograd on FakeTensors whose
// device is 'cuda'. Never part of the pdmssd extension.
//
// Fake tensors carry a device but no data, so the forward of a model runs on fake 'cuda' tensors in any torch
// build. The autograd engine, though, asks the device's guard for its current stream and the accelerator hooks
// for the accelerator type; a CPU-only build registers neither for CUDA ("PyTorch is not linked with support for
// cuda devices", "Cannot access accelerator device when none is available"). This library registers the two:
//  * c10's FakeGuardImpl for CUDA (a current device and stream ids kept in host variables, no-op events);
//  * CUDA hooks that only say "built" and "has a primary context" (getAccelerator() = CUDA); everything else
//    keeps the CPU-only behaviour (hasCUDA() false, torch.cuda.is_available() False, no allocator).
// torch reads the CUDA hooks once, early in `import torch`, so the library must be loaded before that:
// LD_PRELOAD in a process of its own (tests/cuda_emu.py starts it). Only fake tensors can then be on 'cuda'.
#include <ATen/detail/CUDAHooksInterface.h>
#include <c10/core/impl/DeviceGuardImplInterface.h>
#include <c10/core/impl/FakeGuardImpl.h>

namespace at {  // the hooks registry requires its classes in namespace at

struct PdmssdFakeCUDAHooks final : CUDAHooksInterface {
  explicit PdmssdFakeCUDAHooks(CUDAHooksArgs /*unused*/) {}
  bool isBuilt() const override { return true; }
  bool hasPrimaryContext(c10::DeviceIndex /*unused*/) const override { return true; }
};

// registered under the name torch looks up ("CUDAHooks"), which no library of a CPU-only build provides
C10_REGISTER_TYPED_CLASS(CUDAHooksRegistry, "CUDAHooks", PdmssdFakeCUDAHooks)

}  // namespace at

C10_REGISTER_GUARD_IMPL(CUDA, c10::impl::FakeGuardImpl<c10::DeviceType::CUDA>);
