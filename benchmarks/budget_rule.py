"""The accuracy benchmark's budget rule (docs/benchmark.md, "Budget") applied to measured step times.

The rule: B is the largest budget at which the whole benchmark fits in about 15 hours of this machine with two
1-thread trainings side by side. "The whole benchmark" is the run list of ``accuracy_plan``: every main run and
every ablation run at B steps and the convergence run at 2B. This script prints, for each candidate B (multiples of
``--unit`` steps, whole epochs), the estimated training and evaluation hours and the wall time, and names B.

    python benchmarks/budget_rule.py --steps-from WORK --segment ia_ssd_seed0=19200 pdm_a_seed0=12800 \\
        pdm_j_seed0=3200 --eval-from WORK_9600 --doc docs/benchmark.md

Inputs, all measured by the benchmark itself:
- seconds per step of a config: the named training segments of ``--steps-from`` (``results/<run>/train.json``; the
  segment of ``RUN=IT`` is the one that ended at step IT), averaged over the runs of that config (IA-SSD: ia_ssd_cpu;
  PDM-SSD(A), (J) and the ablations: pdm_ssd_cpu). Segments of two trainings side by side give the rule's condition.
- evaluation seconds of a run: the mean over the runs of a config in ``--eval-from`` of the summed ``seconds`` of
  their evaluation records. Their number does not grow with B (the curve has a fixed number of points); an ablation
  run evaluates less than a main run, so the estimate is an upper bound.
- wall time: the summed hours of all runs over ``--jobs``, or the longest single run if that is longer.
"""
import argparse
import glob
import os
import statistics
import sys

BENCH = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, BENCH)

from accuracy_plan import CONVERGENCE, FULL, MAIN, all_specs, read_json, run_seeds  # noqa: E402
from doc_tables import write_between_markers  # noqa: E402

DOC_BEGIN = '<!-- budget rule: written by benchmarks/budget_rule.py --doc, do not edit by hand -->'
DOC_END = '<!-- end of budget rule -->'


def segment_seconds_per_step(work, run, it):
    """Seconds per optimizer step of the training segment of ``run`` in ``work`` that ended at step ``it``."""
    path = os.path.join(work, 'results', run, 'train.json')
    segs = sorted(read_json(path, {'segments': []})['segments'], key=lambda s: s['it'])
    for prev, seg in zip([{'it': 0}] + segs, segs):
        if seg['it'] == it:
            return seg['minutes'] * 60.0 / (it - prev['it']), seg
    raise SystemExit(f'{path}: no training segment ends at step {it} '
                     f'(segments end at {[s["it"] for s in segs] or "none"})')


def eval_seconds(work, run):
    """Summed ``seconds`` of the evaluation records of ``run`` in ``work`` (every JSON but train.json)."""
    files = [f for f in glob.glob(os.path.join(work, 'results', run, '*.json'))
             if os.path.basename(f) != 'train.json']
    if not files:
        raise SystemExit(f'{os.path.join(work, "results", run)}: no evaluation records')
    records = [read_json(f) for f in files]
    return sum(d.get('seconds', 0.0) for d in records if isinstance(d, dict))


def spec_of_run(run):
    for spec in MAIN:
        if run.startswith(spec.name + '_seed'):
            return spec
    raise SystemExit(f'{run}: not a main run of the benchmark ({", ".join(s.name for s in MAIN)})')


def per_cfg(values):
    """{cfg: [value, ...]} -> {cfg: mean}."""
    return {cfg: statistics.fmean(v) for cfg, v in values.items()}


def benchmark_runs():
    """[(cfg, steps in units of B)] of every run of the full benchmark: accuracy_plan's main and ablation runs at B,
    the convergence run at 2B."""
    runs = [(spec.cfg, 1) for spec in all_specs(FULL) for _ in run_seeds(FULL, spec)]
    return runs + [(CONVERGENCE.cfg, 2)]


def estimate(budget, runs, step_s, eval_s, jobs):
    """(training hours, evaluation hours, wall hours) of ``runs`` (:func:`benchmark_runs`) at ``budget`` steps."""
    train = [step_s[cfg] * k * budget for cfg, k in runs]
    evals = [eval_s[cfg] for cfg, _ in runs]
    per_run = [t + e for t, e in zip(train, evals)]
    return sum(train) / 3600.0, sum(evals) / 3600.0, max(sum(per_run) / jobs, max(per_run)) / 3600.0


def choose(runs, step_s, eval_s, args):
    """(the largest candidate budget that fits or None, the table rows up to the first candidate that does not)."""
    rows, chosen = [], None
    for k in range(1, 1000):       # wall time grows with B: stop at the first candidate that does not fit
        b = k * args.unit
        train_h, eval_h, wall_h = estimate(b, runs, step_s, eval_s, args.jobs)
        fits = wall_h <= args.hours
        chosen = b if fits else chosen
        rows.append(f'| {b} | {len(runs)} | {train_h:.1f} | {eval_h:.1f} | {wall_h:.1f} | '
                    f'{"yes" if fits else "no"} |')
        if not fits:
            break
    return chosen, rows


def main():
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--steps-from', required=True, help='benchmark work folder with the timed segments')
    ap.add_argument('--segment', nargs='+', required=True, metavar='RUN=IT',
                    help='training segments to time: run id = the step the segment ended at')
    ap.add_argument('--eval-from', required=True, help='finished benchmark work folder with evaluation records')
    ap.add_argument('--hours', type=float, default=15.0, help='the rule\'s wall-time limit (default 15)')
    ap.add_argument('--jobs', type=int, default=2, help='trainings side by side (default 2)')
    ap.add_argument('--unit', type=int, default=2400, help='candidate budgets are multiples of this (default '
                    '2400 = 4 epochs of 1200 frames at batch 2)')
    ap.add_argument('--doc', help='markdown file with the budget-rule markers to write the table into')
    args = ap.parse_args()

    steps, lines = {}, []
    for item in args.segment:
        run, _, it = item.partition('=')
        if not it.isdigit():
            raise SystemExit(f'--segment {item!r}: expected RUN=IT, e.g. pdm_j_seed0=3200')
        sec, seg = segment_seconds_per_step(args.steps_from, run, int(it))
        steps.setdefault(spec_of_run(run).cfg, []).append(sec)
        lines.append(f'- {run}, segment ending at step {it}: {sec:.3f} s per step '
                     f'({seg.get("jobs", "?")} jobs x {seg.get("threads", "?")} threads, code {seg.get("commit", "?")})')
    evals = {}
    for d in sorted(glob.glob(os.path.join(args.eval_from, 'results', '*_seed*'))):
        run = os.path.basename(d)
        evals.setdefault(spec_of_run(run).cfg, []).append(eval_seconds(args.eval_from, run))
    step_s, eval_s = per_cfg(steps), per_cfg(evals)
    lines += [f'- evaluation of one run, {cfg}: {s / 60:.1f} min (mean of {len(evals[cfg])} runs)'
              for cfg, s in sorted(eval_s.items())]

    runs = benchmark_runs()
    cfgs = {cfg for cfg, _ in runs}
    for what, have, fix in (('step time measured', step_s, 'name a segment of a run of each'),
                            ('evaluation recorded', eval_s, f'--eval-from {args.eval_from} needs a run of each')):
        if cfgs - set(have):
            raise SystemExit(f'no {what} for {sorted(cfgs - set(have))}: {fix}')
    chosen, rows = choose(runs, step_s, eval_s, args)
    table = ['| B (steps) | runs | training h (summed) | evaluation h (summed) | wall h '
             f'({args.jobs} jobs) | fits {args.hours:g} h |', '|---|---|---|---|---|---|'] + rows
    verdict = (f'B = {chosen} steps: the largest multiple of {args.unit} whose estimated wall time is at most '
               f'{args.hours:g} h.' if chosen else f'No multiple of {args.unit} fits {args.hours:g} h.')
    if any(len(v) > 1 for v in steps.values()):
        fast, slow = (choose(runs, {c: f(v) for c, v in steps.items()}, eval_s, args)[0] for f in (min, max))
        verdict += (f' With the fastest / the slowest timed segment of each config instead of their mean: '
                    f'B = {fast} / {slow}.')
    out = lines + [''] + table + ['', verdict]
    print('\n'.join(out))
    if args.doc:
        write_between_markers(args.doc, DOC_BEGIN, DOC_END, out)
        print(f'wrote {args.doc}')


if __name__ == '__main__':
    main()
