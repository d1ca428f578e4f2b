"""Learning curves of the synthetic accuracy benchmark: the curve points of every main run and of the convergence
run, from the cached evaluations, and their plot (``<report>_curves.png``). Imports go one way: accuracy_plan <-
accuracy_curves <- accuracy_report."""
import os
import re

import numpy as np

from accuracy_plan import (CLASSES, CONVERGENCE, HEADLINE, MAIN, convergence_ctx, minutes_at, read_json,
                           train_record, with_convergence)


def curve(ctx, spec, seed):
    """[(step, minutes, metrics)] on the curve frames, from the curve evaluations and the final one."""
    rdir = ctx.result_dir(spec, seed)
    mins = minutes_at(train_record(ctx, spec, seed))
    pts = []
    for name in sorted(os.listdir(rdir)) if os.path.isdir(rdir) else []:
        d = read_json(os.path.join(rdir, name)) if re.fullmatch(r'curve_\d+\.json|final\.json', name) else None
        if d is not None:
            m = d.get('curve_metrics') or d['metrics']
            pts.append((d['it'], mins.get(d['it']), m))
    return sorted(pts, key=lambda p: p[0])


def mean_ap(m):
    vals = [m.get(f'{c}_3d/moderate_R40') for c in CLASSES]
    return None if any(v is None for v in vals) else float(np.mean(vals))


CURVES = [   # (axis label, metric of a curve point)
    ('Car 3D AP_R40 mod (IoU 0.7)', lambda m: m.get(HEADLINE)),
    ('Car 3D AP_R40 mod (IoU 0.5)', lambda m: m.get(HEADLINE + '_loose')),
    ('mean 3D AP_R40 mod (3 classes)', lambda m: mean_ap(m)),
]


def curve_runs(ctx):
    """[(run ctx, spec, seed, label, line style)]: every main run, then the convergence run."""
    styles = ('-', '--', ':')
    runs = [(ctx, s, seed, f'{s.label} seed {seed}', styles[i % len(styles)])
            for s in MAIN for i, seed in enumerate(ctx.scale.seeds)]
    if with_convergence(ctx):
        c = convergence_ctx(ctx)
        runs.append((c, CONVERGENCE, c.scale.seeds[0], f'{CONVERGENCE.label} seed {c.scale.seeds[0]}, '
                     f'{c.total_steps}-step run', '-.'))
    return runs


def plot_curves(ctx):
    """Learning-curve PNG (AP vs steps and vs minutes); False when there is nothing to plot."""
    from pdmssd.vis.common import new_figure, save_png
    series = [(spec, label, style, curve(c, spec, seed)) for c, spec, seed, label, style in curve_runs(ctx)]
    series = [x for x in series if x[3]]
    if not series:
        return False
    fig = new_figure(1200, 1150)
    axes = fig.subplots(len(CURVES), 2)
    colours = {'ia_ssd': '#1f77b4', 'pdm_a': '#ff7f0e', 'pdm_j': '#2ca02c'}
    for spec, label, linestyle, pts in series:
        style = dict(color=colours.get(spec.name), marker='o', linestyle=linestyle, label=label)
        for row, (_, get) in enumerate(CURVES):
            xs = [(p[0], p[1], get(p[2])) for p in pts]
            axes[row][0].plot([x[0] for x in xs], [x[2] for x in xs], **style)
            timed = [x for x in xs if x[1] is not None]
            axes[row][1].plot([x[1] for x in timed], [x[2] for x in timed], **style)
    for row, (name, _) in enumerate(CURVES):
        for col, xl in enumerate(('optimizer steps', 'training minutes')):
            ax = axes[row][col]
            ax.set_xlabel(xl)
            ax.set_ylabel(name)
            ax.set_ylim(bottom=0)
            ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=8)
    fig.tight_layout()
    save_png(fig, ctx.curves_png)
    return True
