"""docs/results.md of the synthetic accuracy benchmark: tables, learning curves and the sim-to-real probe, rendered
from the JSON results that ``benchmarks/accuracy.py`` caches (nothing here trains or evaluates a model)."""
import datetime
import math
import re
import os

import numpy as np

from accuracy_curves import CURVES, curve, curve_runs, plot_curves
from accuracy_eval import BOX_GROUPS, ceiling, match_iou
from accuracy_plan import (ABLATION_TITLES, CLASSES, CONVERGENCE, DIFFS, DISTANCE_CUTS, HEADLINE, MAIN, NMS_KEY,
                           NMS_VALUES, POINT_CUTS, REACH_RADIUS, ablation_rows, all_progress, cfg_get,
                           convergence_ctx, read_json, recipe_sets, run_invocations, segment_commits, spec_cfg,
                           steps_reached, thread_layouts, train_record, with_convergence)
from model_bench_report import machine_line
from pdmssd.utils.provenance import git_commit


# ------------------------------------------------------------------------------------------------ statistics
def per_seed(ctx, spec, getter, name='final.json'):
    """[value per seed] of ``getter(cached json)`` over the seeds whose result exists (None values dropped)."""
    vals = []
    for seed in ctx.seeds(spec):
        d = read_json(os.path.join(ctx.result_dir(spec, seed), name))
        v = getter(d) if d is not None else None
        if v is not None:
            vals.append(float(v))
    return vals


def fmt1(v, scale=1.0, prec=1):
    return '–' if v is None else f'{v * scale:.{prec}f}'


def stat(vals, scale=1.0, prec=1):
    """'mean (min–max)' over seeds; the value alone for one seed; '–' for none."""
    if not vals:
        return '–'
    v = np.asarray(vals, np.float64) * scale
    if len(v) == 1:
        return f'{v[0]:.{prec}f}'
    return f'{v.mean():.{prec}f} ({v.min():.{prec}f}–{v.max():.{prec}f})'


def metric(key, section='metrics'):
    return lambda d: (d.get(section) or {}).get(key)


# ------------------------------------------------------------------------------------------------ report
def md_table(header, rows):
    lines = ['| ' + ' | '.join(header) + ' |', '|' + '---|' * len(header)]
    lines += ['| ' + ' | '.join(str(c) for c in r) + ' |' for r in rows]
    return lines


def table_ap(ctx):
    """Table 2: 3D / BEV AP_R11 and AP_R40 by class and difficulty."""
    header = ['model', 'metric'] + [f'{c[:3]} {d[:3]}' for c in CLASSES for d in DIFFS]
    rows = []
    ceil = ceiling(ctx)['metrics'] if os.path.isfile(ctx.data_dir + '/kitti_infos_val.pkl') else {}
    for kind, rp, loose in (('3d', 'R11', ''), ('3d', 'R40', ''), ('bev', 'R11', ''), ('bev', 'R40', ''),
                            ('3d', 'R40', '_loose'), ('bev', 'R40', '_loose')):
        keys = [f'{c}_{kind}/{d}_{rp}{loose}' for c in CLASSES for d in DIFFS]
        name = f'{kind.upper()} AP_{rp}' + (' loose' if loose else '')
        for spec in MAIN:
            rows.append([spec.label, name] + [stat(per_seed(ctx, spec, metric(k))) for k in keys])
        rows.append(['*GT as detections*', name] + [fmt1(ceil.get(k)) for k in keys])
    return md_table(header, rows)


def table_recall(ctx):
    """Table 4: class-agnostic recall of the GT boxes by the final detections at 3D IoU 0.5 and 0.7."""
    rows = [[s.label] + [stat(per_seed(ctx, s, metric(f'recall/rcnn_{t}')), 100) for t in ('0.5', '0.7')] +
            [stat(per_seed(ctx, s, lambda d: d.get('boxes_per_frame')), prec=1)] for s in MAIN]
    return md_table(['model', 'recall @ IoU 0.5', 'recall @ IoU 0.7', 'boxes / frame'], rows)


def table_box_errors(ctx):
    """Median box errors of the matched detections, and the strict-IoU fraction with one group taken from the GT."""
    errs = [('centre', 'Δxy [m]'), ('z', 'Δz [m]'), ('l', 'Δl [m]'), ('w', 'Δw [m]'), ('h', 'Δh [m]'),
            ('heading', 'Δθ [°]')]
    header = (['model', 'class (loose / strict IoU)', 'GT', 'matched', 'at strict IoU'] + [h for _, h in errs] +
              [f'strict with GT {g}' for g, _ in BOX_GROUPS])
    rows = []
    for c in CLASSES:
        for spec in MAIN:
            def cell(key, scale=1.0, prec=1, c=c, spec=spec):
                def get(d):
                    r = (d.get('box_errors') or {}).get(c) or {}
                    if key == 'matched':
                        return r['matched'] / r['num_gt'] if r.get('num_gt') else None
                    return r.get(key)
                vals = per_seed(ctx, spec, get, 'box_errors.json')
                if key == 'num_gt':                              # the same val frames for every seed
                    return f'{int(vals[0])}' if vals else '–'
                return stat(vals, scale, prec)
            rows.append([spec.label, f'{c} ({match_iou(c, "loose"):g} / {match_iou(c, "strict"):g})',
                         cell('num_gt'), cell('matched', 100), cell('strict', 100)] +
                        [cell(f'err_{k}', prec=1 if k == 'heading' else 2) for k, _ in errs] +
                        [cell(f'oracle_{g}', 100) for g, _ in BOX_GROUPS])
    return md_table(header, rows)


HEAD_KEYS = [('Car 3D mod', 'Car_3d/moderate_R40'), ('Car BEV mod', 'Car_bev/moderate_R40'),
             ('Car 3D mod @0.5', 'Car_3d/moderate_R40_loose'),
             ('Ped 3D mod', 'Pedestrian_3d/moderate_R40'), ('Cyc 3D mod', 'Cyclist_3d/moderate_R40')]


def headline_cells(ctx, spec, name='final.json'):
    return [stat(per_seed(ctx, spec, metric(k), name)) for _, k in HEAD_KEYS]


def table_ablation(ctx, rows):
    header = ['variant', 'run'] + [f'{h} AP_R40' for h, _ in HEAD_KEYS] + ['recall @ 0.5', 'recall @ 0.7', 'seeds']
    out = []
    for label, spec in rows:
        n = len(per_seed(ctx, spec, lambda d: d.get('it')))
        out.append([label, f'`{spec.name}`'] + headline_cells(ctx, spec) +
                   [stat(per_seed(ctx, spec, metric(f'recall/rcnn_{t}')), 100) for t in ('0.5', '0.7')] + [n])
    return md_table(header, out)


def table_nms(ctx):
    header = ['model', 'NMS thresh'] + [f'{h} AP_R40' for h, _ in HEAD_KEYS] + ['boxes / frame']
    rows = []
    for spec in MAIN:
        default = float(cfg_get(spec_cfg(spec), NMS_KEY))
        for thr in NMS_VALUES:
            name = 'final.json' if math.isclose(thr, default) else f'nms_{thr:g}.json'
            tag = f'{thr:g}' + (' (config)' if name == 'final.json' else '')
            rows.append([spec.label, tag] + headline_cells(ctx, spec, name) +
                        [stat(per_seed(ctx, spec, lambda d: d.get('boxes_per_frame'), name))])
    return md_table(header, rows)


def table_breakdown(ctx, kind):
    """AP_R40 (moderate, strict IoU) and recall per points-in-box or distance bin, the three models side by side."""
    from pdmssd.datasets.kitti.eval.breakdown import distance_bins, points_bins
    bins = points_bins(POINT_CUTS) if kind == 'pts' else distance_bins(DISTANCE_CUTS)
    header = ['class', 'bin', 'GT'] + [f'{s.label} 3D AP' for s in MAIN] + [f'{s.label} recall' for s in MAIN]
    rows = []
    for c in CLASSES:
        for label, _, _ in bins:
            ngt = per_seed(ctx, MAIN[0], metric(f'{c}_num_gt/moderate_{kind}_{label}', 'breakdown'))
            rows.append([c, label, int(ngt[0]) if ngt else '–'] +
                        [stat(per_seed(ctx, s, metric(f'{c}_3d/moderate_R40_{kind}_{label}', 'breakdown')))
                         for s in MAIN] +
                        [stat(per_seed(ctx, s, metric(f'{c}_recall_3d/moderate_{kind}_{label}', 'breakdown')), 100)
                         for s in MAIN])
    return md_table(header, rows)


def sparse_difference(ctx):
    """PDM-SSD(J) minus IA-SSD on the sparsest bin, seed by seed (same seed = same data order)."""
    lines = []
    label = f'0-{POINT_CUTS[0]}'
    for c in CLASSES:
        key = f'{c}_3d/moderate_R40_pts_{label}'
        diffs = []
        for seed in ctx.scale.seeds:
            a, b = (read_json(os.path.join(ctx.result_dir(s, seed), 'final.json')) for s in (MAIN[2], MAIN[0]))
            va, vb = (None if d is None else d['breakdown'].get(key) for d in (a, b))
            if va is not None and vb is not None:
                diffs.append(va - vb)
        lines.append(f'- {c}, ≤ {POINT_CUTS[0]} points: PDM-SSD(J) − IA-SSD 3D AP_R40 = {stat(diffs)} over '
                     f'{len(diffs)} seed pair(s)' + (f' (per seed: {", ".join(f"{d:+.1f}" for d in diffs)})'
                                                     if diffs else ''))
    return lines


def table_reach(ctx):
    """Neck diagnostic per points-in-box bin."""
    from pdmssd.datasets.kitti.eval.breakdown import points_bins
    header = ['points in box', 'GT'] + [f'{s.label} covered' for s in MAIN[1:]] + \
        [f'{MAIN[2].label} pseudo ≤ {REACH_RADIUS:g} m'] + [f'{s.label} vote ≤ {REACH_RADIUS:g} m' for s in MAIN]
    rows = []
    for i, (label, _, _) in enumerate(points_bins(POINT_CUTS)):
        def cell(spec, k):
            return stat(per_seed(ctx, spec, lambda d: (d.get('reach') or [{}] * 4)[i].get(k)), 100)
        ngt = per_seed(ctx, MAIN[0], lambda d: (d.get('reach') or [{}] * 4)[i].get('num_gt'))
        rows.append([label, int(ngt[0]) if ngt else '–'] + [cell(s, 'covered') for s in MAIN[1:]] +
                    [cell(MAIN[2], 'pseudo')] + [cell(s, 'vote') for s in MAIN])
    return md_table(header, rows)


def table_cost(ctx):
    data = read_json(os.path.join(ctx.work, 'results', 'cost.json'))
    header = ['model', 'params (training)', 'params (inference)', 'dense GFLOPs', 'CPU latency, batch 1 [ms]']
    rows = []
    for spec in MAIN:
        def vals(k):
            return [v[k] for r, v in (data or {}).get('cost', {}).items() if r.startswith(spec.name + '_seed')]
        p, q = vals('params_train'), vals('params_inference')
        rows.append([spec.label, f'{int(p[0]):,}' if p else '–', f'{int(q[0]):,}' if q else '–',
                     stat(vals('gflops'), prec=2), stat(vals('latency_ms'), prec=0)])
    note = f'{data["threads"]} torch thread(s)' if data else 'not measured yet'
    return md_table(header, rows), note


def table_budget(ctx):
    """Final val results of the main models in every work folder of this data scale, one per step budget (runs
    of ``--steps N``: same data, recipe and seeds, only the one-cycle length differs)."""
    pat = re.compile(rf'{re.escape(ctx.scale.name)}_{ctx.scale.train_frames}f_(\d+)steps$')
    found = []
    for folder in sorted(os.listdir(ctx.out)) if os.path.isdir(ctx.out) else []:
        m = pat.match(folder)
        results = os.path.join(ctx.out, folder, 'results')
        runs = sorted(os.listdir(results)) if m and os.path.isdir(results) else []
        for spec in MAIN:
            for seed in sorted(int(r.rsplit('_seed', 1)[1]) for r in runs if re.fullmatch(rf'{spec.name}_seed\d+', r)):
                d = read_json(os.path.join(results, f'{spec.name}_seed{seed}', 'final.json'))
                if d is None:
                    continue
                rec = read_json(os.path.join(results, f'{spec.name}_seed{seed}', 'train.json'), {'segments': []})
                work = os.path.join(ctx.out, folder)
                found.append((spec, seed, steps_reached(rec) or int(m.group(1)), d['metrics'],
                              sum(s['minutes'] for s in rec['segments']),
                              layout_text(work, ctx.train_dir(spec, seed, work), rec)))
    if len({f[2] for f in found}) < 2:
        return []
    order = {s.name: i for i, s in enumerate(MAIN)}
    found.sort(key=lambda f: (order[f[0].name], f[1], f[2]))
    car = {(spec.name, seed, steps): m.get(HEADLINE) for spec, seed, steps, m, _, _ in found}

    def gain(spec, seed, steps):
        now, half = car[spec.name, seed, steps], car.get((spec.name, seed, steps // 2)) if steps % 2 == 0 else None
        return None if now is None or half is None else now - half
    rows = [[spec.label, seed, steps, fmt1(mins), layout, fmt1(m.get(HEADLINE)), fmt1(gain(spec, seed, steps)),
             fmt1(m.get(HEADLINE + '_loose')), fmt1(m.get('Pedestrian_3d/moderate_R40')),
             fmt1(m.get('Cyclist_3d/moderate_R40')), fmt1(m.get('recall/rcnn_0.7'), 100),
             fmt1(m.get('recall/rcnn_0.5'), 100)]
            for spec, seed, steps, m, mins, layout in found]
    return ['## Training budget', '', 'The same models, data and recipe trained for different numbers of optimizer '
            'steps (`--steps`; each run\'s one-cycle schedule ends at its last step), from every work folder of '
            'this data scale in the `--out` folder. Final val results, '
            'AP_R40 moderate, one row per run; minutes: wall time of its training calls (shared machine when runs '
            'were trained side by side); *gain*: Car 3D @0.7 minus that of the same model and seed at half the '
            'steps.', ''] + md_table(
        ['model', 'seed', 'steps', 'minutes', 'jobs×threads', 'Car 3D @0.7', 'gain', 'Car 3D @0.5', 'Ped 3D @0.5',
         'Cyc 3D @0.5', 'recall @0.7', 'recall @0.5'], rows) + [''] + convergence_verdict(ctx, car) + ['']


def convergence_verdict(ctx, car):
    """The convergence rule on the convergence run: twice the steps must gain less than 2 points."""
    if not with_convergence(ctx):
        return []
    seed, b = ctx.scale.seeds[0], ctx.total_steps
    now, half = car.get((CONVERGENCE.name, seed, 2 * b)), car.get((CONVERGENCE.name, seed, b))
    if now is None or half is None:
        return [f'Convergence: {CONVERGENCE.label} seed {seed} at {2 * b} steps is not trained and evaluated yet.']
    d = now - half
    return [f'**Convergence** (the rule: twice the budget gains less than 2 points of {HEADLINE} @0.7): '
            f'{CONVERGENCE.label} seed {seed} reaches {now:.1f} at {2 * b} steps against {half:.1f} at {b}, '
            f'{d:+.1f} points: ' + (f'converged at {b} steps by the rule.' if d < 2.0 else
                                    f'not converged at {b} steps.') +
            ' One seed: a difference smaller than ~10 points is within what the seed and the thread layout alone '
            'move (docs/benchmark.md).']


def header_lines(ctx, specs):
    s = ctx.scale
    inv = read_json(os.path.join(ctx.work, 'invocations.json'), [])
    wall = sum(r['minutes'] for r in inv)
    done, total, _, left = all_progress(ctx, specs)
    commits = sorted({r['commit'] for r in inv}) or [git_commit()]
    gen = read_json(os.path.join(ctx.data_dir, 'benchmark_stamp.json'), {})
    runs = [f'  - {r["started"]}: {r["minutes"]:.1f} min, ' +
            (f'`python benchmarks/accuracy.py {" ".join(r["argv"])}`, OMP_NUM_THREADS={r["omp_threads"] or "unset"}'
             if 'argv' in r else 'arguments and threads not recorded (an older version of the script)') +
            f', commit {r["commit"]}' for r in inv]
    return [
        '# Synthetic benchmark results', '',
        '_Written by `benchmarks/accuracy.py`; do not edit by hand. What it measures and how: docs/benchmark.md._',
        '',
        f'- git commit the invocations started on: {", ".join(commits)} (the code that trained each run, as its '
        f'training process recorded it: the Runs table)',
        f'- machine: {machine_line()}',
        f'- wall time: {wall:.1f} min over {len(inv)} invocation(s); report written '
        f'{datetime.datetime.now().strftime("%Y-%m-%d %H:%M")}', *runs,
        f'- progress: {done}/{total} runs trained and evaluated' +
        ('' if done == total else f'; about {left:.0f} min of training left, summed over the runs (run the command '
                                  f'again to continue)'),
        f'- data: synthetic KITTI-format scans (`generate_dataset`, seed {s.data_seed}, {s.lidar_columns} LiDAR '
        f'columns): {s.train_frames} train / {s.val_frames} val frames' +
        (f' ({gen["stats"]["mean_points"]:.0f} points, {gen["stats"]["labels"] / max(1, gen["stats"]["frames"]):.1f}'
         f' label rows per frame)' if 'stats' in gen else ''),
        f'- recipe (every model): the configs\' adam_onecycle, batch {ctx.batch}, {ctx.epochs} epoch(s) = '
        f'{ctx.total_steps} optimizer steps per run, GT sampling `{recipe_sets()[1]}`, augmentation of the '
        f'configs; seeds {", ".join(map(str, s.seeds))} for the three main models, the first {s.ablation_seeds} '
        f'of them for each ablation variant',
        '- models: `ia_ssd_cpu.yaml` (IA-SSD), `pdm_ssd_cpu.yaml` with `MODEL.NECK.MODE auxiliary` (PDM-SSD(A)), '
        '`pdm_ssd_cpu.yaml` (PDM-SSD(J)); ablations change one key of PDM-SSD(J)',
        '- cells: mean (min–max) over seeds; AP in %, KITTI official metric on the val split', '']


def write_report(ctx, specs):
    """docs/results.md (or the quick run's copy) from the cached results, and the learning-curve PNG."""
    L = header_lines(ctx, specs)
    L += ['## Table 2: 3D and BEV average precision', '',
          'Strict IoU (Car 0.7, Pedestrian / Cyclist 0.5); *loose*: Car 0.5, Pedestrian / Cyclist 0.25. '
          '*GT as detections* is the metric\'s ceiling on these val frames (the GT boxes scored as detections).', '']
    L += table_ap(ctx) + ['']
    L += ['## Table 4: recall', '', 'Fraction of the GT boxes (3 classes, every difficulty) matched by a final '
          'detection at 3D IoU 0.5 / 0.7, in %.', ''] + table_recall(ctx) + ['']
    L += ['## Box errors: what keeps the detections from the strict IoU', '',
          'Val GT boxes (difficulty easy to hard), each paired with the detection of its class of highest 3D IoU '
          'whatever its score; *matched*: IoU at least the loose threshold (the class column gives loose / strict). '
          'For the matched pairs: the fraction at the strict threshold, the median absolute error (Δ) of the BEV '
          'centre, z, length, width, height and heading (modulo 180°, which the IoU cannot see), and the fraction '
          'that would reach the strict threshold if one group (centre xy, z, size l/w/h, heading) were copied from the '
          'GT box and the rest kept as predicted. Fractions in %.', ''] + table_box_errors(ctx) + ['']
    for table, rows in (ablation_rows(ctx.scale).items() if any(s.group != 'main' for s in specs) else ()):
        L += [f'## {ABLATION_TITLES[table]}', ''] + table_ablation(ctx, rows) + ['']
    L += ['## 3D NMS threshold', '', 'The same trained models evaluated at both thresholds (no retraining).', '']
    L += table_nms(ctx) + ['']
    cost, note = table_cost(ctx)
    L += ['## Table 8: model cost', '', f'Trained models; FLOPs as `benchmarks/model_bench.py` counts them (dense '
          f'aten ops, one val frame); latency: fused inference path, median per frame over the first '
          f'{ctx.scale.latency_frames} val frame(s), runs interleaved, {note}.', ''] + cost + ['']
    L += ['## Sparse objects: AP and recall by LiDAR points in the box', '',
          'Moderate GT, strict IoU, AP_R40 and recall (in %) per bin (docs/evaluation.md, breakdown semantics); '
          'every detection carries its own point count, so false positives fall in their own bin. A bin with '
          'n < 41 GT cannot score above (n − 1)/40 × 100 (the AP_R40 ceiling, docs/evaluation.md).', '']
    L += table_breakdown(ctx, 'pts') + [''] + sparse_difference(ctx) + ['']
    L += ['## AP and recall by distance', '', 'Camera BEV range of the box, metres.', '']
    L += table_breakdown(ctx, 'dist') + ['']
    L += ['## Neck diagnostic: are the sparse objects reached?', '',
          f'GT boxes of the three classes (difficulty easy to hard) per points-in-box bin: *covered* = the box '
          f'centre\'s BEV cell is in the dilated map (`pdm_bev_mask`); *pseudo* = a unique top-K pseudo centre '
          f'(`pdm_pseudo_centers`) lies within {REACH_RADIUS:g} m (BEV); *vote* = a vote (`vote_xyz`) does. In %.',
          ''] + table_reach(ctx) + ['']
    L += ['## The real validation split', ''] + real_split_lines(ctx) + ['']
    L += ['## Sim-to-real: the real KITTI frame 000008', ''] + sim_to_real_lines(ctx) + ['']
    L += table_budget(ctx)
    L += ['## Runs', '', 'Every run of this report: steps trained, wall minutes of its training calls (a shared '
          'machine when runs trained side by side), training segments, and the layout it trained in, jobs '
          '(trainings at once) × torch threads each.', ''] + run_rows(ctx, specs) + ['']
    plotted = plot_curves(ctx)
    L += ['## Learning curves', '']
    if plotted:
        L += [f'![learning curves]({os.path.basename(ctx.curves_png)})', '',
              f'Car 3D AP_R40 moderate at IoU 0.7 and 0.5, and the 3-class mean (3D AP_R40 moderate, strict IoU), on '
              f'the first {ctx.scale.curve_val_frames} val frames against optimizer steps and training minutes (wall '
              f'time of the training calls), one line per main run (seeds: solid, dashed, dotted) and for the convergence '
              f'run (dash-dot; *step / run*: the step of the point and the run\'s budget). The one-cycle schedule of '
              f'each run ends at its last step, so a curve point is a checkpoint of that schedule, not the end of a '
              f'shorter one.', '']
        L += curve_rows(ctx) + ['']
    else:
        L += ['No checkpoints evaluated yet.', '']
    os.makedirs(os.path.dirname(ctx.report), exist_ok=True)
    with open(ctx.report, 'w') as f:
        f.write('\n'.join(L) + '\n')
    return ctx.report


def layout_text(work, train_dir, rec):
    return ', '.join(thread_layouts(rec, run_invocations(work, train_dir))) or '–'


def run_rows(ctx, specs):
    """Every run of the report (the convergence run last): steps trained, training minutes and the jobs × threads
    layout it ran in (the layout changes the float rounding, hence the trajectory, about as much as the seed)."""
    runs = [(ctx, spec) for spec in specs] + ([(convergence_ctx(ctx), CONVERGENCE)] if with_convergence(ctx) else [])
    rows = []
    for c, spec in runs:
        for seed in c.seeds(spec):
            rec = train_record(c, spec, seed)
            if rec['segments']:
                rows.append([c.run_id(spec, seed), f'{steps_reached(rec)}/{c.total_steps}',
                             fmt1(sum(s['minutes'] for s in rec['segments'])), len(rec['segments']),
                             layout_text(c.work, c.train_dir(spec, seed), rec), ', '.join(segment_commits(rec))])
    return md_table(['run', 'steps', 'training minutes', 'segments', 'jobs×threads', 'code (per segment)'], rows) \
        if rows else ['No run has started yet.']


# ------------------------------------------------------------------------------------------------ curves
def curve_rows(ctx):
    """The plotted points as a table (so that the numbers are in the text, too)."""
    rows = []
    for c, spec, seed, _, _ in curve_runs(ctx):
        for it, minutes, m in curve(c, spec, seed):
            rows.append([spec.label, seed, f'{it}/{c.total_steps}', fmt1(minutes)] +
                        [fmt1(get(m)) for _, get in CURVES])
    return md_table(['model', 'seed', 'step / run', 'minutes'] + [name for name, _ in CURVES], rows)



# ------------------------------------------------------------------------------------------------ sim-to-real
LEVELS = {0: 'easy', 1: 'moderate', 2: 'hard'}


def real_split_lines(ctx):
    """Every main run's final checkpoint on the real KITTI frames (``real_split.json``, benchmarks/sim_to_real.py):
    moderate AP_R40 and the confident false positives, with each class's AP ceiling."""
    cols = [('Car', '3D strict', 'Car 3D @0.7'), ('Car', 'BEV strict', 'Car BEV @0.7'),
            ('Car', '3D loose', 'Car 3D @0.5'), ('Car', 'BEV loose', 'Car BEV @0.5'),
            ('Pedestrian', '3D strict', 'Ped. 3D @0.5'), ('Cyclist', '3D strict', 'Cyc. 3D @0.5')]
    rows, first = [], None
    for spec in MAIN:
        for seed in ctx.seeds(spec):
            d = read_json(os.path.join(ctx.result_dir(spec, seed), 'real_split.json'))
            if d is None:
                continue
            r = d['real_split']
            first = first or r
            fp = r['confident_false_positives']
            rows.append([spec.label, seed] + [fmt1(r['ap'].get(c, {}).get(k)) for c, k, _ in cols]
                        + [f'{sum(fp.values())} ({sum(fp.values()) / max(len(fp), 1):.1f} per frame)'])
    if first is None:
        return ['Not run yet: each main run is evaluated on it once it is trained.']
    ceil = ', '.join(f"{c} {a['moderate_positives']} (ceiling {a['ap_ceiling']:.1f})" for c, a in first['ap'].items())
    L = [f"The final checkpoint of every main run on the {len(first['frames'])} real KITTI frames of "
         f"`{first['root']}` (camera field of view; never used to train or to choose anything), moderate AP_R40. "
         f"Moderate positives and the AP ceiling (n − 1)/40 they allow: {ceil}. Confident false positives: "
         f"detections with score ≥ {first['score_thresh']:g} and BEV IoU < 0.1 to every labelled object.", '']
    return L + md_table(['model', 'seed'] + [name for _, _, name in cols] + ['confident FPs'], rows)


def sim_to_real_lines(ctx):
    """The probe's per-object table, pictures and the scene statistics (benchmarks/sim_to_real.py)."""
    d = read_json(os.path.join(ctx.work, 'results', 'sim_to_real.json'))
    if d is None:
        return ['Not run yet: it runs once every main run is trained and evaluated.']
    p, sc = d['probe'], d['scenes']
    L = [f'The main run with the highest {HEADLINE} on the synthetic val split ({d["label"]}, `{d["run"]}`) on the '
         f'real frame ({p["fov_points"]} points in the camera field of view): {p["detections"]} detections, '
         f'{p["detections_score_0.3"]} with score ≥ 0.3. Per labelled object: the detection with the highest 3D IoU '
         f'and its score and class.', '']
    rows = [[o['name'], LEVELS.get(o['difficulty'], 'unknown'), f'{o["distance"]:.1f}', o['points'],
             f'{o["best_iou3d"]:.2f}', f'{o["best_iou_bev"]:.2f}', fmt1(o['score'], prec=2), o['pred_class'] or '–']
            for o in p['objects']]
    L += md_table(['object', 'difficulty', 'distance [m]', 'points', 'best 3D IoU', 'best BEV IoU', 'its score',
                   'its class'], rows)
    strong = [u for u in p['unexplained'] if u['score'] >= 0.3]
    L += ['', f'Detections with BEV IoU < 0.1 to every labelled object: {len(p["unexplained"])}, {len(strong)} of '
              f'them with score ≥ 0.3' + (': ' + ', '.join(f'{u["class"]} {u["score"]:.2f} at {u["distance"]:.0f} m'
                                                           for u in strong[:12]) if strong else '')
          + (f' and {len(strong) - 12} more' if len(strong) > 12 else '') + '.', '']
    here = os.path.dirname(ctx.report)
    for kind in ('bev', 'image'):         # paths relative to the report
        if kind in p['pictures'] and os.path.isfile(os.path.join(here, p['pictures'][kind])):
            L += [f'![{kind}]({p["pictures"][kind]})', '']
    L += [f'How the synthetic scenes differ from this frame: each statistic on the real frame and over the first '
          f'{sc["frames"]} synthetic {sc["split"]} frames (median, 10th–90th percentile), camera field of view.', '']
    num = lambda v: '–' if v is None else (f'{v:.0f}' if abs(v) >= 100 else f'{v:.3g}')  # noqa: E731
    L += md_table(['statistic', 'real 000008', 'synthetic median (p10–p90)', 'real / synthetic'],
                  [[r['meaning'], num(r['real']), f'{num(r["synthetic_median"])} ({num(r["synthetic_p10"])}–'
                    f'{num(r["synthetic_p90"])})', '–' if r['ratio'] is None else f'{r["ratio"]:.2f}']
                   for r in sc['rows']])
    far = [r['meaning'] for r in sc['rows'] if r['real'] is not None and r['synthetic_p10'] is not None
           and not r['synthetic_p10'] <= r['real'] <= r['synthetic_p90']]
    L += ['', 'Outside the synthetic 10th–90th percentile range: ' + ('; '.join(far) if far else 'none') + '.']
    return L
