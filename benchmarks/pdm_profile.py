"""PDM-SSD profile: parameter counts split into backbone / neck / head, and FLOPs per top-level module at batch 1
(the neck's share), for IA-SSD, PDM-SSD(A) and PDM-SSD(J). Per-stage latency is benchmarks/model_bench.py's job;
``--latency N`` adds a cross-check that *interleaves* the three models over N frames (one warm-up), so that load
changes on a shared machine hit all three alike, and prints medians and ratios:

    python benchmarks/pdm_profile.py [--threads 2] [--latency 5]
    python benchmarks/model_bench.py cfgs/kitti_models/ia_ssd.yaml cfgs/kitti_models/pdm_ssd_aux.yaml \
        cfgs/kitti_models/pdm_ssd.yaml

Inputs are synthetic KITTI-like frames of 16384 points (ground plane plus box surfaces in the KITTI range), so the
numbers do not depend on a dataset being installed. Models have random weights (latency and FLOPs do not depend on
the weights).
"""
import argparse
import os
import statistics
import sys
import time

import torch
from torch.utils.flop_counter import FlopCounterMode

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import pdmssd.models as M  # noqa: E402
from pdmssd import ops  # noqa: E402
from pdmssd.config import load_config  # noqa: E402

CFGS = {'IA-SSD': 'ia_ssd.yaml', 'PDM-SSD(A)': 'pdm_ssd_aux.yaml', 'PDM-SSD(J)': 'pdm_ssd.yaml'}


def build(name):
    cfg = load_config(os.path.join(ROOT, 'cfgs', 'kitti_models', CFGS[name]))
    torch.manual_seed(0)
    model = M.build_detector(cfg.MODEL, len(cfg.CLASS_NAMES), point_cloud_range=cfg.DATA_CONFIG.POINT_CLOUD_RANGE,
                             num_point_features=4, class_names=cfg.CLASS_NAMES)
    return model.eval()


def frame(seed, n=16384):
    g = torch.Generator().manual_seed(seed)
    ground = torch.rand(n, 3, generator=g) * torch.tensor([70.4, 80.0, 0.2]) + torch.tensor([0.0, -40.0, -1.8])
    for i in range(12):                                   # a dozen car-sized clusters
        c = torch.tensor([5.0 + 5 * i, -20.0 + 3.5 * i, -1.0])
        sl = slice(i * 600, (i + 1) * 600)
        ground[sl] = c + (torch.rand(600, 3, generator=g) - 0.5) * torch.tensor([3.9, 1.6, 1.5])
    pts = torch.cat([torch.zeros(n, 1), ground, torch.rand(n, 1, generator=g)], 1)
    return {'points': pts, 'batch_size': 1, 'frame_id': ['bench']}


def count(module):
    return sum(p.numel() for p in module.parameters())


def flops_by_module(model, bd):
    mode = FlopCounterMode(display=False, depth=None)
    with torch.no_grad(), mode:
        model(bd)
    per = mode.get_flop_counts()
    total = sum(per['Global'].values())
    top = {k: sum(v.values()) for k, v in per.items() if k.count('.') == 1}
    return total, top


def main():
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--threads', type=int, default=2)
    ap.add_argument('--latency', type=int, default=0, help='interleaved timed frames per model (0 = skip)')
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    print(f'torch {torch.__version__}, {args.threads} threads, ops backend {ops.BACKEND}')
    models = {n: build(n) for n in CFGS}

    print('\n## Parameters (trainable)')
    for n, m in models.items():
        neck = count(m.neck) if hasattr(m, 'neck') else 0
        infer = count(m) - (neck if getattr(m, 'pdm_mode', None) == 'auxiliary' else 0)
        print(f'{n:12s} total {count(m):>10,d}  neck {neck:>8,d}  backbone {count(m.backbone_3d):>10,d}  '
              f'head {count(m.point_head):>8,d}  used at inference {infer:>10,d}')

    print('\n## FLOPs at batch 1 (FlopCounterMode: 2 x multiply-adds of conv/linear/matmul; eval mode unless noted)')
    bd0 = frame(0)
    gt = torch.tensor([[[5.0 + 5 * i, -20.0 + 3.5 * i, -1.0, 3.9, 1.6, 1.5, 0.0, 1.0] for i in range(12)]])
    runs = [(n, m, False) for n, m in models.items()] + [('PDM-SSD(A)', models['PDM-SSD(A)'], True)]
    for n, m, train in runs:
        bd = dict(bd0)
        if train:
            bd['gt_boxes'] = gt
            m.train()
        total, top = flops_by_module(m, bd)
        m.eval()
        neck = next((v for k, v in top.items() if k.endswith('.neck')), 0)
        head = next((v for k, v in top.items() if k.endswith('.point_head')), 0)
        print(f'{n + (" train" if train else ""):18s} total {total / 1e9:6.2f} GFLOP: backbone '
              f'{(total - neck - head) / 1e9:6.2f}, neck {neck / 1e9:5.2f} ({100 * neck / total:4.1f} %), '
              f'head {head / 1e9:5.2f}')

    if args.latency <= 0:
        return
    print(f'\n## CPU latency, batch 1, 16384 points: {args.latency} interleaved frames after 1 warm-up')
    print('(wall = time.perf_counter; cpu = process CPU time of all threads, less sensitive to other load)')
    wall, cpu = {n: [] for n in models}, {n: [] for n in models}
    with torch.no_grad():
        for r in range(args.latency + 1):
            bd = frame(100 + r)
            for n, m in models.items():
                t0, c0 = time.perf_counter(), time.process_time()
                m(dict(bd))
                if r:
                    wall[n].append(time.perf_counter() - t0)
                    cpu[n].append(time.process_time() - c0)
    med = {n: (statistics.median(wall[n]), statistics.median(cpu[n])) for n in models}
    base = med['IA-SSD']
    for n in models:
        w, c = med[n]
        print(f'{n:12s} wall median {1000 * w:8.1f} ms (min {1000 * min(wall[n]):8.1f})  {w / base[0]:.2f}x   '
              f'cpu median {1000 * c:8.1f} ms  {c / base[1]:.2f}x')
    a, j = med['PDM-SSD(A)'], med['PDM-SSD(J)']
    print(f'J / A = {j[0] / a[0]:.2f} wall, {j[1] / a[1]:.2f} cpu (paper: 84 / 68 FPS = {84 / 68:.2f});  '
          f'A / IA-SSD = {a[0] / base[0]:.2f} wall, {a[1] / base[1]:.2f} cpu (paper: 1.00)')


if __name__ == '__main__':
    main()
