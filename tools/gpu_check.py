"""Python half of tools/gpu_check.sh: model timings on the GPU, an AMP training step per model, one summary table.

    python tools/gpu_check.py --summary-in build.tsv --out summary.txt      # what gpu_check.sh runs
    python tools/gpu_check.py --device cpu --configs ia_ssd_cpu --points 2048 --repeats 1 --no-amp   # CPU smoke

Timings: the inference path (``fuse_for_inference``) of the full-size IA-SSD, PDM-SSD(A) and PDM-SSD(J) on
16384-point frames (the synthetic frames of benchmarks/model_bench.py), at batch 1 (median latency with CUDA
events, after warm-up; printed as FPS beside the paper's) and at batch 16 (frames/s). AMP: ``torch.autocast``
(float16 with a GradScaler on CUDA, bfloat16 on CPU) training steps of each config; the loss must stay finite.
Without CUDA (and ``--device cuda``) it prints why and exits 0 with every GPU row marked SKIP.
"""
import argparse
import copy
import math
import os
import statistics
import sys
import time

import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.join(ROOT, 'benchmarks'))

import model_bench as mb  # noqa: E402
from pdmssd.models import load_data_to_device  # noqa: E402
from pdmssd.models.model_utils.fuse import fuse_for_inference  # noqa: E402

DEFAULT_CONFIGS = ['ia_ssd', 'pdm_ssd_aux', 'pdm_ssd']
# PDM-SSD paper, Table 8: inference speed on one NVIDIA RTX 3090 (IA-SSD, PDM-SSD(A), PDM-SSD)
PAPER_FPS = {'ia_ssd': 84, 'pdm_ssd_aux': 84, 'pdm_ssd': 68}


def cuda_unavailable_reason():
    """None when CUDA can run our kernels, else a one-line reason."""
    if torch.version.cuda is None:
        return f'torch {torch.__version__} is a CPU-only build'
    if not torch.cuda.is_available():
        return f'torch {torch.__version__} (CUDA {torch.version.cuda}) sees no GPU'
    return None


class Timer:
    """Wall time of one call: CUDA events on a GPU (queued work included), perf_counter on CPU."""

    def __init__(self, device):
        self.cuda = device.type == 'cuda'

    def __call__(self, fn):
        if self.cuda:
            start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            start.record()
            fn()
            end.record()
            torch.cuda.synchronize()
            return start.elapsed_time(end) / 1e3
        t0 = time.perf_counter()
        fn()
        return time.perf_counter() - t0


def time_inference(name, device, points, batch_size, repeats, warmup):
    """Median seconds of one forward of the fused model on ``batch_size`` frames."""
    model, cfg, n_feat = mb.build(name)
    fused = fuse_for_inference(model.to(device))
    batch = load_data_to_device(mb.make_batch(points, batch_size, n_feat), device)
    timer = Timer(device)

    def run():
        with torch.no_grad():
            fused(copy.copy(batch))
    for _ in range(warmup):
        run()
    return statistics.median(timer(run) for _ in range(repeats))


def amp_steps(name, device, points, steps, batch_size=2):
    """``steps`` autocast training steps; returns (all losses finite, median step seconds, last loss)."""
    model, cfg, n_feat = mb.build(name)
    model = model.to(device).train()
    batch = load_data_to_device(mb.make_batch(points, batch_size, n_feat, with_boxes=True), device)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    cuda = device.type == 'cuda'
    dtype = torch.float16 if cuda else torch.bfloat16
    scaler = torch.amp.GradScaler('cuda') if cuda else None
    timer, times, losses = Timer(device), [], []

    def step():
        with torch.autocast(device.type, dtype=dtype):
            ret, _, _ = model(copy.copy(batch))
        opt.zero_grad(set_to_none=True)
        loss = ret['loss']
        if scaler is not None:
            scaler.scale(loss).backward()
            scaler.step(opt)
            scaler.update()
        else:
            loss.backward()
            opt.step()
        losses.append(float(loss.detach()))
    for _ in range(steps):
        times.append(timer(step))
    return all(math.isfinite(v) for v in losses), statistics.median(times), losses[-1]


def inference_row(name, t1, tb, big_batch):
    """Summary row of one model: batch-1 latency ``t1`` and batch-``big_batch`` time ``tb`` (seconds)."""
    paper = f' (paper: {PAPER_FPS[name]} FPS on an RTX 3090)' if name in PAPER_FPS else ''
    return (f'{name} inference', 'ok', f'batch 1: {t1 * 1e3:.1f} ms = {1 / t1:.1f} FPS{paper}; '
                                       f'batch {big_batch}: {big_batch / tb:.1f} frames/s')


def read_rows(path):
    """Rows 'check<TAB>status<TAB>detail' written by gpu_check.sh."""
    if not path or not os.path.exists(path):
        return []
    with open(path) as f:
        return [tuple((ln.rstrip('\n').split('\t') + ['', ''])[:3]) for ln in f if ln.strip()]


def table(rows):
    w = [max(len(r[i]) for r in rows + [('check', 'status', 'detail')]) for i in range(3)]
    line = lambda r: f'{r[0]:<{w[0]}}  {r[1]:<{w[1]}}  {r[2]}'  # noqa: E731
    return '\n'.join([line(('check', 'status', 'detail')), '-' * (w[0] + w[1] + 30)] + [line(r) for r in rows])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--device', default='cuda')
    ap.add_argument('--configs', nargs='*', default=DEFAULT_CONFIGS)
    ap.add_argument('--points', type=int, default=16384)
    ap.add_argument('--repeats', type=int, default=20)
    ap.add_argument('--warmup', type=int, default=5)
    ap.add_argument('--big-batch', type=int, default=16)
    ap.add_argument('--amp-steps', type=int, default=1)
    ap.add_argument('--no-amp', action='store_true')
    ap.add_argument('--summary-in', default=None, help='rows of the shell half (build, op tests)')
    ap.add_argument('--out', default=None, help='also write the summary table here')
    args = ap.parse_args(argv)
    rows = list(read_rows(args.summary_in))
    device = torch.device(args.device)
    reason = cuda_unavailable_reason() if device.type == 'cuda' else None
    if reason:
        print(f'[gpu_check] SKIP model checks: {reason}')
        rows.append(('models on GPU', 'SKIP', reason))
    else:
        for name in args.configs:
            try:
                t1 = time_inference(name, device, args.points, 1, args.repeats, args.warmup)
                tb = time_inference(name, device, args.points, args.big_batch, max(3, args.repeats // 4), 2)
                rows.append(inference_row(name, t1, tb, args.big_batch))
            except Exception as err:  # noqa: BLE001 - the table reports every failure, then the script fails
                rows.append((f'{name} inference', 'FAIL', f'{type(err).__name__}: {err}'[:200]))
            if args.no_amp:
                continue
            try:
                finite, dt, last = amp_steps(name, device, args.points, args.amp_steps)
                rows.append((f'{name} AMP train', 'ok' if finite else 'FAIL',
                             f'{args.amp_steps} step(s), batch 2, {dt * 1e3:.0f} ms/step (the first includes '
                             f'warm-up), loss {last:.3f}' + ('' if finite else ' (non-finite loss)')))
            except Exception as err:  # noqa: BLE001
                rows.append((f'{name} AMP train', 'FAIL', f'{type(err).__name__}: {err}'[:200]))
    dev = torch.cuda.get_device_name(0) if device.type == 'cuda' and not reason else str(device)
    text = f'gpu_check summary (torch {torch.__version__}, CUDA {torch.version.cuda}, device {dev})\n' + table(rows)
    print(text)
    if args.out:
        with open(args.out, 'w') as f:
            f.write(text + '\n')
    return 1 if any(r[1] == 'FAIL' for r in rows) else 0


if __name__ == '__main__':
    sys.exit(main())
