"""Where a model's time goes, by op kind and by matmul shape: the profile section of benchmarks/model_bench.py.

One call of a function runs under ``torch.profiler`` (after a warm-up call). Every leaf op's self CPU time is put in
one kind: matmul, one-pass scale MLP (ops.group_mlp_max: a grouped scale's layers and max-pool in one kernel),
point ops (FPS, ball query, grouping, top-k, NMS), gather / copy / alloc, batch norm, elementwise, reductions,
other. What no op accounts for (the profiled wall time less the summed self times) is *outside ops*:
Python, module calls, the dispatcher and the profiler's own cost. The profiled run is slower than an unprofiled one
(each op event costs a few microseconds), so the report shows the unprofiled wall time beside it.

Matmuls are grouped by shape, each with its FLOPs (1 multiply-add = 2 FLOPs) and the rate it ran at inside the
model; :func:`isolated_rates` times the same op at the same shape alone, beside the 2048^2 rate, which separates
"this shape is slow on this machine" from "the model runs it slowly" (cold caches, the calls around it).
"""
import statistics
import time

import torch

MATMUL = ('aten::mm', 'aten::addmm', 'aten::bmm', 'aten::baddbmm', 'aten::addmv', 'aten::mv', 'aten::dot',
          'mkldnn::_linear_pointwise', 'mkldnn::_convolution_pointwise', 'aten::mkldnn_convolution',
          'aten::convolution_backward', 'aten::_convolution', 'aten::_mkldnn_reshape')
POINT_OPS = ('aten::topk', 'aten::sort', 'aten::argsort', 'torchvision::nms')
MOVES = ('index', 'gather', 'scatter', 'copy', 'cat', 'stack', 'empty', 'zeros', 'ones', 'full', 'clone',
         'contiguous', 'to', '_to_copy', 'resize', 'fill', 'narrow', 'slice', 'select', 'as_strided', 'view',
         'reshape', 'expand', 'transpose', 'permute', 't', 'unsqueeze', 'squeeze', 'flatten', 'split', 'chunk',
         'unbind', 'repeat', 'masked_select', 'nonzero', 'arange', 'lift_fresh', 'alias', 'detach', 'set_',
         'new_zeros', 'new_empty', 'new_full', 'zero_', 'take', 'where', 'embedding')
REDUCTIONS = ('segment_reduce', 'max', 'amax', 'min', 'amin', 'sum', 'mean', 'argmax', 'argmin', 'norm', 'any',
              'all', 'cumsum', 'logsumexp', 'prod', 'var', 'std')
ONE_PASS = 'pdmssd::group_mlp_max'   # a grouped scale's layers and max-pool in one kernel (ops.group_mlp_max)
KINDS = ('matmul', 'one-pass scale MLP', 'point ops', 'gather / copy / alloc', 'batch norm', 'elementwise',
         'reductions', 'other')


def op_kind(name):
    """The kind of a profiled op name (see the module docstring)."""
    if name in MATMUL or 'linear' in name or name.endswith('::matmul'):
        return 'matmul'
    if name == ONE_PASS:
        return 'one-pass scale MLP'
    if name.startswith('pdmssd::') or name in POINT_OPS:
        return 'point ops'
    if 'batch_norm' in name:
        return 'batch norm'
    base = name.split('::')[-1].strip('_').rstrip('_')
    if base in MOVES or base.split('_')[0] in ('index', 'scatter', 'copy', 'empty', 'gather', 'masked'):
        return 'gather / copy / alloc'
    if base in REDUCTIONS or base.startswith(('max_', 'min_', 'sum_')):
        return 'reductions'
    if name.startswith('aten::'):
        return 'elementwise'
    return 'other'


def matmul_flops(name, shapes):
    """FLOPs of one matmul call from its input shapes, or None where they do not tell (e.g. a conv backward)."""
    try:
        if name == 'aten::mm':
            (m, k), (_, n) = shapes[0], shapes[1]
        elif name == 'aten::addmm':
            (m, k), (_, n) = shapes[1], shapes[2]
        elif name == 'aten::bmm':
            (b, m, k), (_, _, n) = shapes[0], shapes[1]
            return 2.0 * b * m * k * n
        elif name == 'mkldnn::_linear_pointwise':
            x, w = shapes[0], shapes[1]
            m, k, n = (x[0] if len(x) == 2 else x[0] * x[1]), x[-1], w[0]
        elif name == 'mkldnn::_convolution_pointwise':   # 'same' padding, stride 1 (the heatmap branch's convs)
            (b, c, h, w_), (co, _, kh, kw) = shapes[0], shapes[1]
            return 2.0 * b * co * h * w_ * c * kh * kw
        else:
            return None
    except (IndexError, TypeError, ValueError):
        return None
    return 2.0 * m * k * n


PHASE = 'phase:'   # record_function ranges named 'phase:<name>' split one profiled call into phases


def _events(prof):
    """(name, shapes, self ms, start us) of every profiled op call, and {phase: (start us, end us)}.
    record_function ranges are not ops (their self time is Python: counted as outside ops)."""
    ops, phases = [], {}
    for e in prof.events():
        if e.name.startswith(PHASE):
            phases[e.name[len(PHASE):]] = (e.time_range.start, e.time_range.end)
        elif e.name.startswith(('aten::', 'mkldnn::', 'pdmssd::', 'torchvision::', 'prims::')):
            ops.append((e.name, tuple(tuple(s) for s in (e.input_shapes or ())), e.self_cpu_time_total / 1e3,
                        e.time_range.start))
    return ops, phases


def _summary(events, wall_ms):
    kinds = {k: [0.0, 0] for k in KINDS}
    mm = {}
    for name, shapes, ms, _ in events:
        kind = op_kind(name)
        kinds[kind][0] += ms
        kinds[kind][1] += 1
        if kind == 'matmul':
            rec = mm.setdefault((name, shapes), dict(op=name, shape=shapes, calls=0, ms=0.0, gflop=0.0))
            rec['calls'] += 1
            rec['ms'] += ms
            f = matmul_flops(name, shapes)
            rec['gflop'] = None if f is None or rec['gflop'] is None else rec['gflop'] + f / 1e9
    ops_ms = sum(v[0] for v in kinds.values())
    matmuls = sorted(mm.values(), key=lambda r: -r['ms'])
    for r in matmuls:
        r['rate'] = r['gflop'] / (r['ms'] / 1e3) if r['gflop'] and r['ms'] > 0 else None
    return dict(wall_ms=wall_ms, ops_ms=ops_ms, kinds=kinds, matmuls=matmuls, outside_ms=max(wall_ms - ops_ms, 0.0))


def profile_call(fn, warmup=1):
    """Profile one call of ``fn`` (after ``warmup`` unprofiled calls). Returns dict(all=summary, phases={name:
    summary}) with one summary per phase that ``fn`` marks with ``record_function('phase:<name>')``, in time
    order; a summary is dict(wall_ms (profiled), ops_ms, kinds {kind: [ms, calls]}, matmuls [dict(op, shape,
    calls, ms, gflop, rate)] slowest first, outside_ms)."""
    from torch.profiler import ProfilerActivity, profile
    for _ in range(warmup):
        fn()
    with profile(activities=[ProfilerActivity.CPU], record_shapes=True) as prof:
        t0 = time.perf_counter()
        fn()
        wall = (time.perf_counter() - t0) * 1e3
    events, phases = _events(prof)
    return {'all': _summary(events, wall),
            'phases': {name: _summary([e for e in events if a <= e[3] < b], (b - a) / 1e3)
                       for name, (a, b) in sorted(phases.items(), key=lambda kv: kv[1][0])}}


def _replay(rec):
    """A callable running the matmul of profile record ``rec`` alone on random inputs of its shapes, or None."""
    op, shapes = rec['op'], rec['shape']
    try:
        args = [torch.randn(s) if len(s) else None for s in shapes]
        if op == 'aten::mm':
            a, b = args[0], args[1]
            return lambda: torch.mm(a, b)
        if op == 'aten::addmm':
            c, a, b = args[0], args[1], args[2]
            return lambda: torch.addmm(c, a, b)
        if op == 'aten::bmm':
            a, b = args[0], args[1]
            return lambda: torch.bmm(a, b)
        if op == 'mkldnn::_linear_pointwise':
            x, w = args[0], args[1]
            bias = torch.randn(w.shape[0])
            return lambda: torch.ops.mkldnn._linear_pointwise(x, w, bias, 'relu', [], '')
    except (RuntimeError, TypeError, IndexError):
        return None
    return None


def isolated_rates(matmuls, top=8, repeats=5):
    """GFLOP/s of the ``top`` most expensive matmul shapes, each run alone (median of ``repeats``), interleaved
    with one 2048^2 matmul per round. Returns (rate of 2048^2, [rate or None per record of matmuls[:top]])."""
    n = 2048
    a, b = torch.randn(n, n), torch.randn(n, n)
    fns = [lambda: a @ b] + [_replay(r) for r in matmuls[:top]]
    times = [[] for _ in fns]
    for fn in fns:
        if fn is not None:
            fn()
    for _ in range(repeats):
        for i, fn in enumerate(fns):
            if fn is not None:
                t0 = time.perf_counter()
                fn()
                times[i].append(time.perf_counter() - t0)
    med = [statistics.median(t) if t else None for t in times]
    rates = [(r['gflop'] / r['calls']) / m if (m and r['gflop']) else None for r, m in zip(matmuls[:top], med[1:])]
    return 2 * n ** 3 / med[0] / 1e9, rates


def shape_text(rec):
    """'(L, C_in) x (C_out, C_in)'-style text of a matmul record's input shapes (bias and empty inputs left out)."""
    shapes = [s for s in rec['shape'] if len(s) >= 2]
    return ' x '.join('(' + ', '.join(str(d) for d in s) + ')' for s in shapes)
