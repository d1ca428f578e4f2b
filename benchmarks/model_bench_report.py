"""The markdown report of ``benchmarks/model_bench.py`` (docs/performance.md) from the rows its sections measured,
and the one-line machine description that the accuracy benchmark's report shares."""
import datetime
import os
import platform


def machine_line():
    import torch
    from pdmssd import ops
    from pdmssd.utils.common_utils import cpu_model_name
    cpu = cpu_model_name()
    cap = torch.backends.cpu.get_cpu_capability() if hasattr(torch.backends, 'cpu') else '?'
    return (f'{cpu}, {os.cpu_count()} logical cores, ISA {cap}; torch {torch.__version__}, ops backend '
            f'{ops.BACKEND}; python {platform.python_version()}')


def num(v, spec):
    """``v`` formatted with ``spec``, '-' for None."""
    return '-' if v is None else format(v, spec)


def fmt_delta(v):
    return 'count differs' if v is None else f'{v:.1e}'


def profile_section(title, prof, threads, top_shapes=8):
    """Markdown lines of one profile of benchmarks/model_profile.py: time per op kind (per phase where the call
    marked phases) and the most expensive matmul shapes with their rates in the model and alone."""
    from model_profile import KINDS, shape_text
    parts = dict(prof['phases'], all=prof['all'])     # the phases in time order, then the whole call
    cols = list(parts)
    whole = prof['all']
    L = [f'### {title}, {threads} threads', '',
         f'Unprofiled median {prof["wall_unprofiled_ms"]:.0f} ms; profiled {whole["wall_ms"]:.0f} ms, of which ops '
         f'{whole["ops_ms"]:.0f} ms in {sum(c for _, c in whole["kinds"].values())} op calls.', '',
         '| kind | ' + ' | '.join(f'{c} ms' for c in cols) + ' | share | calls |',
         '|---|' + '---|' * (len(cols) + 2)]
    for kind in KINDS + ('outside ops',):
        def ms(c):
            return parts[c]['outside_ms'] if kind == 'outside ops' else parts[c]['kinds'][kind][0]
        calls = '-' if kind == 'outside ops' else str(whole['kinds'][kind][1])
        L.append(f'| {kind} | ' + ' | '.join(f'{ms(c):.1f}' for c in cols) +
                 f' | {ms("all") / whole["wall_ms"] * 100:.0f} % | {calls} |')
    L.append('| wall (profiled) | ' + ' | '.join(f'{parts[c]["wall_ms"]:.1f}' for c in cols) + ' | 100 % | |')
    mm = whole['matmuls'][:top_shapes]
    if mm:
        flop = sum(r['gflop'] or 0.0 for r in whole['matmuls'])
        mm_ms = whole['kinds']['matmul'][0]
        L += ['', f'Matmuls: {flop:.2f} GFLOP in {mm_ms:.0f} ms ({flop / max(mm_ms, 1e-9) * 1e3:.0f} GFLOP/s; '
              f'the 2048^2 matmul ran at {prof["rate_2048"]:.0f} GFLOP/s beside the shapes below, so the matmul floor '
              f'of this call is {flop / prof["rate_2048"] * 1e3:.0f} ms). Most expensive shapes:', '',
              '| op | input shapes | calls | ms | GFLOP | GFLOP/s in the model | GFLOP/s alone |',
              '|---|---|---|---|---|---|---|']
        for r, alone in zip(mm, prof['isolated']):
            L.append(f'| `{r["op"]}` | {shape_text(r)} | {r["calls"]} | {r["ms"]:.1f} | {num(r["gflop"], ".2f")} | '
                     f'{num(r["rate"], ".0f")} | {num(alone, ".0f")} |')
    L.append('')
    return L


def joint_cost_lines(stages, inf, threads, joint='pdm_ssd', aux='pdm_ssd_aux'):
    """Where PDM-SSD(J)'s extra latency over PDM-SSD(A) goes, from the per-stage times: one paragraph."""
    if joint not in stages or aux not in stages:
        return []
    lat = {r['config']: r['new_ms'] for r in inf if r['threads'] == threads}
    extra = {k: stages[joint][k] - stages[aux].get(k, 0.0) for k in stages[joint]}
    total = sum(stages[joint].values()) - sum(stages[aux].values())
    top = sorted(extra.items(), key=lambda kv: -kv[1])[:3]
    return [f'PDM-SSD(J) / PDM-SSD(A) latency: {lat[joint] / lat[aux]:.2f}x ({lat[joint]:.0f} / {lat[aux]:.0f} ms; '
            f'the paper\'s 1.24x is on a GPU). Of the {total:.0f} ms that J\'s stages take beyond A\'s: ' +
            ', '.join(f'{k} {v:+.0f} ms' for k, v in top) + '. In the joint mode the neck (point dilation, '
            'feature filling, the 3x3 heatmap convolutions) runs at inference and its top heatmap cells '
            '(MODEL.POINT_HEAD.NUM_PSEUDO_CENTERS: 256 in pdm_ssd.yaml) join the 256 votes as query centres of the '
            'last SA layer, which so groups and runs its largest MLP for twice the centres; in the auxiliary mode the '
            'neck is a training-only branch that inference skips.', '']


MALLOC_BEGIN = '<!-- malloc bench: written by benchmarks/malloc_bench.py --doc, do not edit by hand -->'
MALLOC_END = '<!-- end of malloc bench -->'


def allocator_section(doc):
    """The allocator section of docs/performance.md, which benchmarks/model_bench.py appends when it rewrites the
    whole file: the heading, what it measures, and the table of benchmarks/malloc_bench.py between the markers as
    ``doc`` has it now (or a placeholder)."""
    table = ['Not measured yet: `python benchmarks/malloc_bench.py --doc docs/performance.md`.']
    if doc and os.path.isfile(doc):
        with open(doc) as f:
            text = f.read()
        i, j = text.find(MALLOC_BEGIN), text.find(MALLOC_END)
        if 0 <= i < j:
            table = text[i + len(MALLOC_BEGIN):j].strip('\n').split('\n')
    return ['## Allocator: glibc keeps freed memory', '',
            '`tools/train.py`, `tools/test.py`, `tools/demo.py` and `pdmssd.api.Detector` call '
            '`common_utils.keep_freed_memory()`: glibc\'s malloc keeps freed memory in the heap instead of unmapping '
            'every block above its mmap threshold, so a pass does not fault in the pages of its large activations '
            'again (this benchmark runs in-process with it, as those tools do). The cost: the resident memory stays '
            'at its peak. `PDMSSD_KEEP_FREED_MEMORY=0`, or a `MALLOC_*` / `GLIBC_TUNABLES` setting of your own, '
            'leaves malloc alone. `benchmarks/malloc_bench.py` measures each case in fresh processes with and '
            'without it:', '', MALLOC_BEGIN, *table, MALLOC_END, '']


def report(args, inf, batch, sizes, train, stages, profiles, cpu_sized):
    """docs/performance.md as text; ``cpu_sized``: the configs whose training speed-up has a target."""
    L = ['# Performance', '',
         '_Written by `benchmarks/model_bench.py`; do not edit by hand._', '',
         f'- machine: {machine_line()}',
         f'- date: {datetime.datetime.now().strftime("%Y-%m-%d %H:%M")}',
         f'- command: `python benchmarks/model_bench.py {" ".join(args.argv)}`'.replace('  ', ' ').rstrip(),
         f'- load average (1 min) at start / end: {args.load[0]:.1f} / {args.load[1]:.1f} on {os.cpu_count()} '
         f'cores' + (' -- **the machine was busy: other processes shared the cores, so these timings (threads > 1 '
                     'worst of all) are not the machine\'s; rerun on a quiet machine**' if args.load[0] >
                     0.5 + (os.cpu_count() or 1) / 2 else ''),
         f'- input: synthetic frames of {args.points} points (batch 1 unless stated), random weights, '
         f'{args.repeats} timed runs per variant (median), variants interleaved', '',
         '## Inference, batch 1', '',
         '*reference* = unfused model, channels-first shared MLPs (the code before the inference path); '
         '*inference* = `fuse_for_inference` (BatchNorm folded, rows layout, compact rows), what `tools/test.py`, '
         'the API and the demo run; *real frame* = the inference path on the bundled real KITTI frame 000008 (its '
         'points in the camera field of view, 16384 drawn at random). Floor = dense GFLOPs / measured matmul rate: '
         'what the model\'s matmuls cost at the 2048^2 rate. *executed* = the GFLOPs the inference path runs.', '',
         'The inference path folds every BatchNorm into the conv / linear layer before it and runs the shared MLPs '
         'as matmuls (addmm, bias in the product, in-place ReLU) on a (rows, channels) layout where each grouped '
         'neighbour is one row: the feature part of each scale\'s first layer is applied to the N source points '
         'before grouping. On a CPU with AVX2 + FMA each grouped scale then runs in one kernel '
         '(`ops.group_mlp_max`, *one-pass scale MLP* in the profiles): for blocks of centres of about 256 rows it '
         'gathers the rows, adds the relative xyz times their weights, runs every further layer on a register '
         'tile against packed weights, and reduces the last layer to each ball\'s maximum before its bias and '
         'ReLU (both monotonic, so the maxima are the same). No activation leaves the cache, and only a ball\'s '
         'distinct neighbours are computed: a ball with fewer than K points repeats its first neighbour in the '
         'empty slots (the synthetic frames\' uniform far-range ground leaves most slots repeated, a real frame '
         'far fewer). Elsewhere the layers run one by one as matmuls. `--no_fuse` (tools/test.py, tools/demo.py) or `Detector(..., fuse=False)` turns the '
         'folding off. torch.compile is not used: the model\'s point ops and data-dependent shapes break its '
         'graphs.', '',
         '| config | threads | matmul GFLOP/s | dense GFLOPs | executed GFLOPs | point-op GFLOPs (est.) | '
         'reference ms | inference ms | reference / floor | inference / floor | speed-up | real frame: dense / '
         'executed GFLOPs | real frame ms | real frame / floor | max abs delta boxes | scores |',
         '|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|']
    for r in inf:
        L.append(f'| {r["config"]} | {r["threads"]} | {r["rate"]:.0f} | {r["dense"]:.2f} | {r["executed"]:.2f} | '
                 f'{r["ops"]:.2f} | '
                 f'{r["ref_ms"]:.0f} | {r["new_ms"]:.0f} | {r["ref_x"]:.2f}x | {r["new_x"]:.2f}x | '
                 f'{r["ref_ms"] / r["new_ms"]:.2f}x | {r["real_dense"]:.2f} / {r["real_executed"]:.2f} | '
                 f'{r["real_ms"]:.0f} | {r["real_x"]:.2f}x | {fmt_delta(r["db"])} | {fmt_delta(r["ds"])} |')
    top = max(r['threads'] for r in inf)
    checks = [r for r in inf if r['threads'] == top]
    L += ['', f'Target (inference / floor <= 1.3x at {top} threads): synthetic frames ' + ', '.join(
        f'{r["config"]} {r["new_x"]:.2f}x {"met" if r["new_x"] <= 1.3 else "NOT met"}' for r in checks) +
        '; real frame ' + ', '.join(
        f'{r["config"]} {r["real_x"]:.2f}x {"met" if r["real_x"] <= 1.3 else "NOT met"}' for r in checks), '']
    if stages:
        names = list(stages)
        keys = []
        for s in stages.values():
            keys += [k for k in s if k not in keys]
        L += [f'## Inference path per stage, batch 1, {top} threads [ms]', '',
              '| stage | ' + ' | '.join(names) + ' |', '|---|' + '---|' * len(names)]
        for k in keys:
            L.append(f'| {k} | ' + ' | '.join(f'{stages[n][k]:.1f}' if k in stages[n] else '-' for n in names) + ' |')
        L.append('')
        L += joint_cost_lines(stages, inf, top)
    if batch:
        bs = args.batch
        L += ['## Batch and threads (inference path)', '',
              f'| config | threads | batch 1 ms | batch 1 frames/s | batch {bs} frames/s |', '|---|---|---|---|---|']
        for r in batch:
            L.append(f'| {r["config"]} | {r["threads"]} | {r["b1_ms"]:.0f} | {r["b1_fps"]:.2f} | {r["bn_fps"]:.2f} |')
        L.append('')
    if sizes:
        ns = sorted(next(iter(sizes.values())))
        L += [f'## Input size (inference path, batch 1, {top} threads) [ms]', '',
              '| config | ' + ' | '.join(f'{n} pts' for n in ns) + ' |', '|---|' + '---|' * len(ns)]
        for name, d in sizes.items():
            L.append(f'| {name} | ' + ' | '.join(f'{d[n]:.0f}' for n in ns) + ' |')
        L.append('')
    if train:
        variants = ('reference', 'channels_first', 'default', 'compiled', 'with_data')
        L += [f'## Training step (forward + backward + optimizer), batch {args.train_batch}', '',
              'Points per frame: the config\'s training NUM_POINTS; optimizer: the config\'s (`adam_onecycle`). '
              '*reference* = the code before the speed work: channels-first shared MLPs, the optimizer updating one '
              'parameter at a time; *channels_first* = the default before the rows layout: channels first, '
              'multi-tensor optimizer (bitwise the same parameters as the reference); *default* = what '
              '`tools/train.py` runs: the rows layout (same parameters, same maths, other float rounding; '
              '`--mlp_layout channels_first` switches back), multi-tensor optimizer; *compiled* = the default through '
              '`torch.compile` (`tools/train.py --compile`; the compile time is not in the rate but in its own '
              'column); *with_data* = the default plus fetching each batch from the config\'s training data pipeline '
              '(16 synthetic frames: reading, GT sampling, augmentation, point sampling, collation, in the main '
              'process as benchmarks/accuracy.py trains). The other variants step on one fixed batch. *compiled* and '
              '*with_data* run for the CPU-sized configs at the largest thread count.', '',
              '| config | threads | points | ' + ' | '.join(f'{v} frames/s' for v in variants) + ' | ' +
              ' | '.join(f'{v} / ref' for v in variants[1:]) + ' | compile s |',
              '|---|---|---|' + '---|' * (2 * len(variants))]

        def ratio(r, v):
            return None if r[f'{v}_fps'] is None else r[f'{v}_fps'] / r['reference_fps']
        for r in train:
            fps = ' | '.join('-' if r[f'{v}_fps'] is None else f'{r[f"{v}_fps"]:.2f}' for v in variants)
            rat = ' | '.join('-' if ratio(r, v) is None else f'{ratio(r, v):.2f}x' for v in variants[1:])
            comp = '-' if r.get('compile_s') is None else f'{r["compile_s"]:.0f}'
            L.append(f'| {r["config"]} | {r["threads"]} | {r["points"]} | {fps} | {rat} | {comp} |')
        target = [r for r in train if r['config'] in cpu_sized and r['with_data_fps'] is not None]
        if target:
            L += ['', 'The training target (`tools/train.py` per step against the code of 68ccd08) is measured '
                  'by `benchmarks/train_bench.py` (docs/training.md). Here, data included, against the reference '
                  'on its fixed batch (so this ratio also pays for the data pipeline): ' +
                  ', '.join(f'{r["config"]} {ratio(r, "with_data"):.2f}x' for r in target) + '. Model only: ' +
                  ', '.join(f'{r["config"]} {r["threads"]} thr default {ratio(r, "default"):.2f}x' +
                            (f', compiled {ratio(r, "compiled"):.2f}x' if r['compiled_fps'] is not None else '')
                            for r in train if r['config'] in cpu_sized)]
        L.append('')
    for title, prof in profiles.items():
        L += profile_section(title, prof, top)
    return '\n'.join(L) + '\n'
