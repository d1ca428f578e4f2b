"""Benchmark of pdmssd.ops on the CPU: compiled extension vs pure-torch fallback vs peer libraries.

    python benchmarks/ops_bench.py            # full table (a few minutes on 2 cores)
    python benchmarks/ops_bench.py --quick    # batch 1 only, fewer repeats

Prints median milliseconds per call and ratios side by side, measured in one run (compare ratios, not
absolute times, between machines). Peers: fpsample (every FPS variant it has, start index 0) and scipy
cKDTree / pykdtree for ball query; for each peer it says whether it returns our answer.
Sizes are IA-SSD's (16384 input points, SA layers 0-2). FPS's second stage runs on a shuffled subset
(FPS is prefix-consistent: on an FPS-ordered input it would trivially return 0..M-1).
"""
import argparse
import os
import platform
import statistics
import time

import numpy as np
import torch

import pdmssd.ops as ops


def machine():
    model = platform.processor()
    try:
        with open('/proc/cpuinfo') as fh:
            model = next(line.split(':', 1)[1].strip() for line in fh if line.startswith('model name'))
    except (OSError, StopIteration):
        pass
    return (f'machine: {os.cpu_count()} logical CPUs, {model}; torch {torch.__version__}, '
            f'{torch.get_num_threads()} torch threads; ops backends {ops.available_backends()}')


def timeit(fn, repeat):
    fn()  # warm-up (allocations, lazy init)
    ts = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts) * 1e3


def cloud(kind, n, batch, seed):
    """LiDAR-scale clouds: 'uniform' in a 70 x 80 x 4 m box; 'clustered': 60 % in 150 Gaussian blobs
    (objects, sigma 0.2-1.5 m), 40 % on a noisy ground plane with range-dependent density."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(batch):
        if kind == 'uniform':
            p = rng.uniform([0, -40, -3], [70, 40, 1], size=(n, 3))
        else:
            nb = int(0.6 * n)
            c = rng.uniform([0, -40, -2], [70, 40, 0], size=(150, 3))
            s = rng.uniform(0.2, 1.5, size=(150, 1))
            k = rng.integers(0, 150, nb)
            blobs = c[k] + rng.normal(size=(nb, 3)) * s[k]
            r = 70 * rng.uniform(size=n - nb) ** 2  # denser near the sensor
            a = rng.uniform(-np.pi / 2, np.pi / 2, n - nb)
            ground = np.stack([r * np.cos(a), r * np.sin(a), -1.7 + 0.05 * rng.normal(size=n - nb)], 1)
            p = np.concatenate([blobs, ground])[rng.permutation(n)]
        out.append(p)
    return torch.as_tensor(np.stack(out), dtype=torch.float32)


def on_backend(name, fn):
    with ops.use_backend(name):
        return fn()


def fmt_row(cells, widths):
    return ' | '.join(str(c).rjust(w) for c, w in zip(cells, widths))


def bench_fps(args, rows):
    import fpsample
    variants = [('fps_sampling', {}), ('fps_npdu_sampling', {}), ('fps_npdu_kdtree_sampling', {}),
                ('bucket_fps_kdtree_sampling', {}), ('bucket_fps_kdline_sampling', {'h': 5}),
                ('bucket_fps_kdline_sampling', {'h': 7})]
    for kind in ('uniform', 'clustered'):
        for batch in args.batches:
            full = cloud(kind, 16384, batch, seed=1)
            perm = torch.randperm(16384, generator=torch.Generator().manual_seed(2))[:4096]
            for n, m, xyz in ((16384, 4096, full), (4096, 1024, full[:, perm].contiguous())):
                have = ops.available_backends()
                t_ext = timeit(lambda: on_backend('ext', lambda: ops.furthest_point_sample(xyz, m)),
                               args.repeat) if 'ext' in have else float('nan')
                ref = on_backend(have[0], lambda: ops.furthest_point_sample(xyz, m))
                t_torch = timeit(lambda: on_backend('torch', lambda: ops.furthest_point_sample(xyz, m)),
                                 args.torch_repeat)
                pts = [xyz[b].numpy() for b in range(batch)]
                peers = []
                for name, kw in variants:
                    fn = getattr(fpsample, name)
                    t = timeit(lambda: [fn(p, m, start_idx=0, **kw) for p in pts], args.repeat)
                    got = np.stack([fn(p, m, start_idx=0, **kw) for p in pts]).astype(np.int64)
                    same_seq = np.array_equal(got, ref.numpy())
                    same_set = all(set(got[b]) == set(ref[b].tolist()) for b in range(batch))
                    label = name + ''.join(f' h={v}' for v in kw.values())
                    peers.append((label, t, same_seq, same_set))
                best = min(peers, key=lambda p: p[1])
                rows.append(('FPS', kind, batch, f'{n}->{m}', t_ext, t_torch, best, peers))


def first_k_from_lists(lists, k):
    idx = np.zeros((len(lists), k), dtype=np.int64)
    for i, lst in enumerate(lists):
        if lst:
            h = sorted(lst)[:k]
            idx[i] = h[0]
            idx[i, :len(h)] = h
    return idx


def bench_ball_query(args, rows):
    from pykdtree.kdtree import KDTree
    from scipy.spatial import cKDTree
    layers = [(16384, 4096, 0.2, 16), (16384, 4096, 0.8, 32), (4096, 1024, 0.8, 16), (4096, 1024, 1.6, 32),
              (1024, 256, 1.6, 16), (1024, 256, 4.8, 32)]
    for kind in ('uniform', 'clustered'):
        for batch in args.batches:
            full = cloud(kind, 16384, batch, seed=3)
            have = ops.available_backends()
            sub = {16384: full}
            for n in (4096, 1024, 256):  # each layer's points are FPS samples of the previous one
                prev = sub[4 * n]
                i = on_backend(have[0], lambda: ops.furthest_point_sample(prev, n))
                sub[n] = torch.stack([prev[b, i[b]] for b in range(batch)])
            for n, m, r, k in layers:
                xyz, centres = sub[n], sub[m]
                t_ext = timeit(lambda: on_backend('ext', lambda: ops.ball_query(r, k, xyz, centres)),
                               args.repeat) if 'ext' in have else float('nan')
                ref = on_backend(have[0], lambda: ops.ball_query(r, k, xyz, centres)).numpy()
                t_torch = timeit(lambda: on_backend('torch', lambda: ops.ball_query(r, k, xyz, centres)),
                                 args.torch_repeat)
                pts = [xyz[b].numpy() for b in range(batch)]
                cts = [centres[b].numpy() for b in range(batch)]
                peers = []

                def knn(tree_cls):
                    res = []
                    for p, c in zip(pts, cts):
                        _, ii = tree_cls(p).query(c, k=k, distance_upper_bound=r)
                        res.append(ii)
                    return res

                for label, cls in (('cKDTree kNN<r (build+query)', cKDTree), ('pykdtree kNN<r (build+query)', KDTree)):
                    t = timeit(lambda: knn(cls), args.repeat)
                    got = knn(cls)
                    same = []
                    for b in range(batch):
                        for row_got, row_ref in zip(got[b], ref[b]):
                            s_got = {int(v) for v in row_got if v < n}
                            same.append(s_got == set(row_ref.tolist()) or (not s_got and row_ref[0] == 0))
                    peers.append((label, t, False, float(np.mean(same))))

                def ball_lists():
                    return [first_k_from_lists(cKDTree(p).query_ball_point(c, r), k) for p, c in zip(pts, cts)]

                t = timeit(ball_lists, max(1, args.repeat // 2))
                exact = np.array_equal(np.stack(ball_lists()), ref)
                peers.append(('cKDTree ball+first k', t, exact, 1.0 if exact else 0.0))
                best = min(peers[:2], key=lambda p: p[1])
                rows.append(('ball_query', kind, batch, f'{m}c/{n}p r{r} k{k}', t_ext, t_torch, best, peers))


def peer_note(p):
    """FPS peers carry (same sequence, same set) booleans; ball-query peers (identical, share of balls)."""
    if isinstance(p[3], bool):
        return 'same sequence' if p[2] else ('same set only' if p[3] else 'different')
    return 'identical' if p[2] else f'{100 * p[3]:.0f}% balls same'


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--quick', action='store_true', help='batch 1 only, fewer repeats')
    ap.add_argument('--only', choices=['fps', 'ball_query'], help='run one op only')
    ap.add_argument('--threads', type=int, default=None,
                    help='torch/OpenMP threads for everything (default: torch default, i.e. all cores)')
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    args.batches = (1,) if args.quick else (1, 2)
    args.repeat = 3 if args.quick else 9
    args.torch_repeat = 1 if args.quick else 3
    print(machine())
    rows = []
    if args.only in (None, 'fps'):
        bench_fps(args, rows)
    if args.only in (None, 'ball_query'):
        bench_ball_query(args, rows)
    head = ['op', 'cloud', 'B', 'size', 'ext ms', 'torch ms', 'torch/ext', 'fastest peer', 'peer ms',
            'peer/ext', 'peer same answer']
    w = [10, 9, 1, 22, 6, 8, 9, 30, 7, 8, 17]
    print()
    print(fmt_row(head, w))
    print('-|-'.join('-' * x for x in w))
    for op, kind, batch, size, t_ext, t_torch, best, peers in rows:
        same = peer_note(best)
        print(fmt_row([op, kind, batch, size, f'{t_ext:.2f}', f'{t_torch:.1f}', f'{t_torch / t_ext:.1f}x',
                       best[0], f'{best[1]:.2f}', f'{best[1] / t_ext:.1f}x', same], w))
    print('\nall peers (ms; answer compared with ours):')
    for op, kind, batch, size, t_ext, _, _, peers in rows:
        desc = '; '.join(f'{p[0]} {p[1]:.2f} ({peer_note(p)})' for p in peers)
        print(f'  {op} {kind} B={batch} {size}: ext {t_ext:.2f}; {desc}')


if __name__ == '__main__':
    main()
