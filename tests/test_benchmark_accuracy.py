"""benchmarks/accuracy.py: run plan, recipe, formatting, the imports between the benchmark scripts; and the --quick
run end to end, stopped by its budget, resumed, and run again with nothing left to do."""
import ast
import graphlib
import json
import os
import re
import subprocess
import sys
import time

import numpy as np
import pytest

from conftest import REPO_ROOT

sys.path.insert(0, os.path.join(REPO_ROOT, 'benchmarks'))
import accuracy as acc  # noqa: E402
import accuracy_eval as ev  # noqa: E402
import accuracy_plan as plan  # noqa: E402
import accuracy_report as report  # noqa: E402

SCRIPT = os.path.join(REPO_ROOT, 'benchmarks', 'accuracy.py')
SECTIONS = ('## Table 2', '## Table 4', '## Box errors', '## SH degree (Table 5',
            '## Fusion (Table 6', '## Loss switches',
            '## 3D NMS threshold', '## Table 8', '## Sparse objects', '## AP and recall by distance',
            '## Neck diagnostic', '## The real validation split', '## Sim-to-real', '## Training budget', '## Runs',
            '## Learning curves')


def test_full_plan_has_every_variant():
    specs = {s.name: s for s in plan.all_specs(plan.FULL)}
    assert list(specs)[:3] == ['ia_ssd', 'pdm_a', 'pdm_j']
    assert specs['pdm_a'].sets == ('MODEL.NECK.MODE', 'auxiliary')
    extra = {n: s.sets for n, s in specs.items() if s.group != 'main'}
    assert extra == {
        'pdm_j_sh_degree_2': ('MODEL.NECK.SH_DEGREE', '2'),
        'pdm_j_sh_degree_4': ('MODEL.NECK.SH_DEGREE', '4'),
        'pdm_j_fusion_straight': ('MODEL.NECK.FUSION', 'straight'),
        'pdm_j_loss_fixed': ('MODEL.POINT_HEAD.LOSS_CONFIG.REFERENCE_RES_LOSS', 'False',
                             'MODEL.POINT_HEAD.LOSS_CONFIG.CORNER_LOSS_ANCHOR', 'gt')}
    rows = plan.ablation_rows(plan.FULL)
    assert [label for label, _ in rows['sh']] == ['degree 2', 'degree 3', 'degree 4']
    assert dict(rows['sh'])['degree 3'] is plan.ABLATION_BASE       # the config's own value is the main run
    assert len(plan.all_specs(plan.QUICK)) == 6                       # 3 models + one value per ablation


def test_every_variant_has_the_same_recipe():
    specs = plan.all_specs(plan.FULL)
    plan.check_same_recipe(specs)                  # raises SystemExit on a difference
    cfg = plan.spec_cfg(specs[0])
    groups = [a for a in cfg.DATA_CONFIG.DATA_AUGMENTOR.AUG_CONFIG_LIST if a.NAME == 'gt_sampling'][0].SAMPLE_GROUPS
    assert list(groups) == json.loads(plan.recipe_sets()[1])
    assert plan.spec_cfg(specs[3]).MODEL.NECK.SH_DEGREE == 2


def test_step_plan_and_curve_steps():
    args = acc.parse_args(['--out', '/tmp/unused'])
    ctx = plan.make_ctx(args)
    assert ctx.steps_per_epoch == 600 and ctx.total_steps == 21600 and ctx.report.endswith('docs/results.md')
    assert ctx.curve_steps(plan.MAIN[0]) == [3600, 7200, 10800, 14400, 18000, 21600]
    assert ctx.curve_steps(plan.all_specs(plan.FULL)[-1]) == [21600]         # ablations: final checkpoint only
    quick = plan.make_ctx(acc.parse_args(['--quick', '--out', '/tmp/unused']))
    assert quick.total_steps == 6 and not quick.report.startswith(os.path.join(REPO_ROOT, 'docs'))
    # the convergence run: twice the steps, first seed, in the folder a --steps 2N run uses, same data
    conv = plan.convergence_ctx(ctx)
    assert conv.total_steps == 43200 and conv.scale.seeds == (0,) and conv.data_dir == ctx.data_dir
    assert conv.work == plan.make_ctx(acc.parse_args(['--out', '/tmp/unused', '--steps', '43200'])).work
    assert plan.convergence_ctx(quick).total_steps == 12


def benchmark_imports():
    """{module: the benchmarks/*.py modules it imports}, from the source (imports inside functions too)."""
    bench = os.path.join(REPO_ROOT, 'benchmarks')
    names = {f[:-3] for f in os.listdir(bench) if f.endswith('.py')}
    graph = {}
    for name in names:
        with open(os.path.join(bench, name + '.py')) as f:
            tree = ast.parse(f.read())
        deps = set()
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                deps |= {a.name.split('.')[0] for a in node.names}
            elif isinstance(node, ast.ImportFrom) and node.level == 0:
                deps.add(node.module.split('.')[0])
        graph[name] = (deps & names) - {name}
    return graph


def test_benchmark_scripts_import_each_other_without_a_circle():
    """The run plan is its own module: the evaluations and the report import it, nothing imports the orchestrator
    (accuracy.py) back but the zoo builder, which reads the benchmark's finished runs (same flags), and the
    imports between all benchmark scripts form no circle."""
    graph = benchmark_imports()
    assert graph['accuracy_plan'] == set()
    assert 'accuracy_plan' in graph['accuracy_eval'] and 'accuracy_eval' in graph['accuracy_report']
    assert graph['accuracy_curves'] == {'accuracy_plan'} and 'accuracy_curves' in graph['accuracy_report']
    assert 'accuracy_report' in graph['accuracy']
    assert sorted(m for m, deps in graph.items() if 'accuracy' in deps) == ['model_zoo']
    assert not any('model_zoo' in deps for deps in graph.values())
    list(graphlib.TopologicalSorter(graph).static_order())          # raises graphlib.CycleError on a circle


def test_statistics_format():
    assert report.stat([]) == '–'
    assert report.stat([0.5], 100) == '50.0'
    assert report.stat([10.0, 14.0]) == '12.0 (10.0–14.0)'


def test_work_order_main_models_first_and_ablation_seeds():
    ctx = plan.make_ctx(acc.parse_args(['--out', '/tmp/unused']))
    order = [(c.total_steps, c.run_id(s, k)) for c, s, k in acc.work_order(ctx, plan.all_specs(ctx.scale))]
    main = [(21600, f'{m}_seed{k}') for k in (0, 1, 2) for m in ('ia_ssd', 'pdm_a', 'pdm_j')]
    abl = [(21600, f'pdm_j_{a}_seed{k}') for k in (0, 1) for a in ('sh_degree_2', 'sh_degree_4', 'fusion_straight',
                                                                 'loss_fixed')]
    assert order == main + [(43200, 'pdm_j_seed0')] + abl        # the convergence run after the main runs
    one = plan.make_ctx(acc.parse_args(['--out', '/tmp/unused', '--ablation-seeds', '1']))
    assert len(acc.work_order(one, plan.all_specs(one.scale))) == 9 + 1 + 4
    assert one.work == ctx.work          # the number of ablation seeds does not change the folder


def test_models_and_report_for_a_longer_run(tmp_path):
    args = acc.parse_args(['--out', str(tmp_path), '--steps', '3000', '--seeds', '0', '--models', 'pdm_a', 'ia_ssd',
                           '--report', str(tmp_path / 'long.md')])
    ctx = plan.make_ctx(args)
    specs = plan.all_specs(ctx.scale, args.models)
    assert [ctx.run_id(s, k) for _, s, k in acc.work_order(ctx, specs)] == ['ia_ssd_seed0', 'pdm_a_seed0']
    assert ctx.total_steps == 3000 and ctx.work.endswith('full_1200f_3000steps')
    assert ctx.report == str(tmp_path / 'long.md') and ctx.curves_png == str(tmp_path / 'long_curves.png')


class _FakeTrainTool:
    """tools/train.py as train_run calls it: stops at --max_iters, or at ``stop_at`` like a budget stop; each call
    reports the next of ``versions`` as the code its training process ran."""

    def __init__(self, versions, stop_at=None):
        self.versions, self.stop_at, self.calls = list(versions), stop_at, 0

    def main(self, argv, stop_signals=None):
        from pdmssd.train.train_loop import TrainState
        it = int(argv[argv.index('--max_iters') + 1])
        reason = 'max_iters'
        if self.stop_at is not None and self.stop_at < it:
            it, reason = self.stop_at, 'max_minutes'
        self.calls += 1
        return {'state': TrainState(it=it), 'reason': reason, 'signal': None, 'code_version': self.versions.pop(0),
                'last_ckpt': f'/run/ckpt/checkpoint_iter_{it}.pth'}

    @staticmethod
    def stop_if_signalled(result):
        return result


def test_each_segment_records_the_code_its_training_process_ran_and_records_are_kept(tmp_path, monkeypatch):
    ctx = plan.make_ctx(acc.parse_args(['--quick', '--out', str(tmp_path)]))
    spec = plan.MAIN[0]
    assert ctx.curve_steps(spec) == [3, 6]
    monkeypatch.setitem(acc._TOOLS, 'train', _FakeTrainTool(['0.1.0+aaa'], stop_at=2))
    assert acc.train_run(ctx, spec, 0) is False                          # stopped by the budget at step 2
    first = plan.train_record(ctx, spec, 0)['segments']
    monkeypatch.setitem(acc._TOOLS, 'train', _FakeTrainTool(['0.1.0+bbb-dirty', '0.1.0+bbb-dirty']))
    assert acc.train_run(ctx, spec, 0) is True
    rec = plan.train_record(ctx, spec, 0)
    assert rec['segments'][:1] == first and rec['done']
    assert [(s['it'], s['reason'], s['commit'], s['checkpoint']) for s in rec['segments']] == [
        (2, 'max_minutes', '0.1.0+aaa', 'checkpoint_iter_2.pth'), (3, 'max_iters', '0.1.0+bbb-dirty',
                                                                    'checkpoint_iter_3.pth'),
        (6, 'max_iters', '0.1.0+bbb-dirty', 'checkpoint_iter_6.pth')]
    assert plan.segment_commits(rec) == ['0.1.0+aaa', '0.1.0+bbb-dirty']
    assert plan.segment_commits({'segments': [{'it': 3}]}) == ['not recorded']    # a record of an older script


def test_an_invocation_record_is_written_once_then_only_its_minutes_change(tmp_path, monkeypatch):
    ctx = plan.make_ctx(acc.parse_args(['--quick', '--out', str(tmp_path)]))
    older = {'started': '2026-01-01T10:00:00', 'minutes': 30.0, 'commit': 'aaa', 'argv': [], 'jobs': 1,
             'omp_threads': '1'}
    plan.write_json(os.path.join(ctx.work, 'invocations.json'), [older])
    monkeypatch.setattr(acc, 'git_commit', lambda: 'bbb')
    acc.record_invocation(ctx)
    monkeypatch.setattr(acc, 'git_commit', lambda: 'ccc (with uncommitted changes)')   # the checkout moved on
    ctx.cache['t0'] -= 60
    acc.record_invocation(ctx)
    inv = plan.read_json(os.path.join(ctx.work, 'invocations.json'))
    assert len(inv) == 2 and inv[0] == older and inv[1]['commit'] == 'bbb'
    assert inv[1]['minutes'] == pytest.approx(1.0, abs=0.05)


def test_budget_table_collects_every_step_budget(tmp_path):
    """The training-budget table lists the final results of the same models from every work folder of the data
    scale (one per --steps), in model, seed, step order; with a single budget it is left out."""
    ctx = plan.make_ctx(acc.parse_args(['--out', str(tmp_path), '--steps', '9600']))
    def put(steps, run, car, minutes):
        d = tmp_path / f'full_1200f_{steps}steps' / 'results' / run
        d.mkdir(parents=True)
        (d / 'final.json').write_text(json.dumps({'metrics': {plan.HEADLINE: car, 'recall/rcnn_0.7': 0.1}}))
        if steps == 2400:    # a layout recorded by the invocation, none by the segments
            (d.parent.parent / 'invocations.json').write_text(json.dumps([{'jobs': 2, 'omp_threads': '1'}]))
        (d / 'train.json').write_text(json.dumps({'segments': [{'it': steps, 'minutes': minutes}]}))
    put(1200, 'pdm_a_seed0', 10.5, 13.0)
    assert report.table_budget(ctx) == []
    put(4800, 'pdm_a_seed0', 30.0, 50.0)
    put(2400, 'ia_ssd_seed0', 7.6, 19.0)
    put(1200, 'ia_ssd_seed0', 3.9, 9.4)
    (tmp_path / 'quick_6f_4steps' / 'results' / 'ia_ssd_seed0').mkdir(parents=True)   # another scale: ignored
    lines = report.table_budget(ctx)
    rows = [line for line in lines if line.startswith('| IA') or line.startswith('| PDM')]
    assert [r.split(' | ')[:4] + r.split(' | ')[5:7] for r in rows] == [
        ['| IA-SSD', '0', '1200', '9.4', '3.9', '–'], ['| IA-SSD', '0', '2400', '19.0', '7.6', '3.7'],
        ['| PDM-SSD(A)', '0', '1200', '13.0', '10.5', '–'], ['| PDM-SSD(A)', '0', '4800', '50.0', '30.0', '–']]
    assert rows[0].split(' | ')[10] == '10.0'          # recall in %
    assert [r.split(' | ')[4] for r in rows[:2]] == ['–', '2×1']    # 1200: no record of a layout
    assert 'PDM-SSD(J) seed 0 at 19200 steps is not trained and evaluated yet' in '\n'.join(lines)
    put(9600, 'pdm_j_seed0', 50.0, 80.0)
    put(19200, 'pdm_j_seed0', 51.5, 160.0)
    verdict = [line for line in report.table_budget(ctx) if line.startswith('**Convergence**')]
    assert 'reaches 51.5 at 19200 steps against 50.0 at 9600, +1.5 points: converged at 9600' in verdict[0]
    (tmp_path / 'full_1200f_19200steps' / 'results' / 'pdm_j_seed0' / 'final.json').write_text(
        json.dumps({'metrics': {plan.HEADLINE: 58.0}}))
    assert 'not converged at 9600 steps' in '\n'.join(report.table_budget(ctx))


def test_box_errors_pairs_each_gt_with_its_best_detection():
    """Hand-made boxes whose IoU is known: a car 0.4 m too high (IoU 1.1 / 1.9), a car predicted flipped by 180°
    (IoU 1), a car without a detection; a pedestrian without difficulty (left out) and one whose only detection
    is a cyclist (unmatched)."""
    car = np.array([10.0, 2.0, -1.0, 4.0, 1.8, 1.5, 0.3], np.float32)
    high, flip, far = car.copy(), car + np.float32([0, 6, 0, 0, 0, 0, 0]), car + np.float32([20, 0, 0, 0, 0, 0, 0])
    high[2] += 0.4
    flip_det = flip.copy()
    flip_det[6] += np.pi
    ped = np.array([5.0, -3.0, -1.0, 0.8, 0.6, 1.7, 0.0], np.float32)
    frames = [(np.array(['Car', 'Car', 'Pedestrian']), np.stack([car, flip, ped]), np.array([0, 1, -1]),
               np.array(['Car', 'Car', 'Car']), np.stack([high, flip_det, far + np.float32([0, 30, 0, 0, 0, 0, 0])])),
              (np.array(['Car', 'Pedestrian']), np.stack([far, ped]), np.array([2, 0]),
               np.array(['Cyclist']), ped[None])]
    out = ev.box_errors(frames, ['Car', 'Pedestrian'])
    c = out['Car']
    assert (c['num_gt'], c['matched']) == (3, 2)
    assert c['strict'] == 0.5                                        # the flipped box only
    assert c['err_z'] == pytest.approx(0.2, abs=1e-5)                # median of 0.4 and 0
    assert c['err_heading'] == pytest.approx(0.0, abs=1e-3) and c['err_centre'] == pytest.approx(0.0, abs=1e-5)
    assert c['oracle_z'] == 1.0 and c['oracle_centre'] == c['oracle_size'] == c['oracle_heading'] == 0.5
    assert out['Pedestrian'] == {'num_gt': 1, 'matched': 0}
    assert ev.match_iou('Car', 'strict') == 0.7 and ev.match_iou('Cyclist', 'loose') == 0.25


def _run(out, *extra, timeout=600):
    env = dict(os.environ, OMP_NUM_THREADS='1')
    t0 = time.time()
    proc = subprocess.run([sys.executable, SCRIPT, '--quick', '--out', str(out), *extra], capture_output=True,
                          text=True, env=env, timeout=timeout)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return proc.stdout, time.time() - t0


@pytest.mark.slow
@pytest.mark.subprocess
def test_quick_run_stops_resumes_and_skips_finished_work(tmp_path):
    out = tmp_path / 'acc'
    # 1) a budget far too small: it stops cleanly with an unfinished run and still writes its report
    text, _ = _run(out, '--budget-minutes', '0.25')
    assert 'time budget reached' in text
    work = type(out)(plan.make_ctx(acc.parse_args(['--quick', '--out', str(out)])).work)   # not the 2x run's
    report = work / 'results.md'
    assert re.search(r'progress: [0-6]/7 runs', report.read_text())

    # 2) no budget: continues and finishes every run
    text, _ = _run(out)
    assert '7/7 runs done' in text
    md = report.read_text()
    for heading in SECTIONS:
        assert heading in md, heading
    assert 'progress: 7/7 runs trained and evaluated' in md
    assert re.search(r'\*\*Convergence\*\* .* PDM-SSD\(J\) seed 0 reaches -?\d+\.\d at 12 steps against', md)
    assert (work / 'results_curves.png').stat().st_size > 10_000
    assert not (out.parent / 'docs').exists()
    # every table has numbers (a value cell), none is empty
    for part in md.split('\n## ')[1:]:
        assert re.search(r'\| -?\d+(\.\d+)?( \(|\s*\|)', part), part[:200]
    assert '| PDM-SSD(J) | 3D AP_R40 |' in md and '| IA-SSD | 0.1 |' in md
    real = md.split('## The real validation split')[1].split('\n## ')[0]
    assert '11 real KITTI frames' in real and 'Car 17 (ceiling 40.0)' in real, real[:400]   # 29 Cars, 17 moderate
    assert all(f'| {label} | 0 |' in real for label in ('IA-SSD', 'PDM-SSD(A)', 'PDM-SSD(J)')), real

    # 3) again: nothing to train or evaluate, done quickly
    stamps = {p: p.stat().st_mtime for p in (work / 'results').rglob('*.json')}
    text, seconds = _run(out, timeout=300)
    assert '7/7 runs done' in text and ' step ' not in text and 'evaluated' not in text
    assert seconds < 90
    assert stamps == {p: p.stat().st_mtime for p in stamps}


def test_budget_rule_names_the_largest_budget_that_fits(tmp_path, monkeypatch, capsys):
    """benchmarks/budget_rule.py on hand-made records: IA-SSD 0.3 s and PDM 0.45 s per step (the step times the
    budget was first chosen with), one minute of evaluation per run. Summed over the 9 main runs and 8 ablation
    runs at B and the convergence run at 2B: B * (3 * 0.3 + 16 * 0.45) s of training, over two jobs."""
    import budget_rule

    def record(work, run, name, data):
        os.makedirs(work / 'results' / run, exist_ok=True)
        (work / 'results' / run / name).write_text(json.dumps(data))

    steps, evals = tmp_path / 'steps', tmp_path / 'evals'
    record(steps, 'ia_ssd_seed0', 'train.json', {'segments': [{'it': 3200, 'minutes': 99.0},
                                                              {'it': 6400, 'minutes': 16.0}]})   # 0.3 s / step
    record(steps, 'pdm_j_seed0', 'train.json', {'segments': [{'it': 1600, 'minutes': 12.0}]})  # 0.45 s / step
    for run in ('ia_ssd_seed0', 'pdm_a_seed0', 'pdm_j_seed0'):
        record(evals, run, 'final.json', {'seconds': 45.0})
        record(evals, run, 'curve_1600.json', {'seconds': 15.0})
        record(evals, run, 'train.json', {'segments': [], 'seconds': 1e6})       # training, not evaluation
    doc = tmp_path / 'doc.md'
    doc.write_text(f'intro\n{budget_rule.DOC_BEGIN}\nold\n{budget_rule.DOC_END}\nend\n')
    argv = ['budget_rule.py', '--steps-from', str(steps), '--segment', 'ia_ssd_seed0=6400', 'pdm_j_seed0=1600',
            '--eval-from', str(evals), '--doc', str(doc)]
    monkeypatch.setattr(sys, 'argv', argv)
    budget_rule.main()
    out = capsys.readouterr().out
    rows = {int(r[0]): r[1:] for r in (line.strip('|').split(' | ') for line in out.splitlines())
            if r[0].strip().isdigit()}
    assert sorted(rows) == [2400 * k for k in range(1, 7)]      # up to the first that does not fit
    for b, (runs, train_h, eval_h, wall_h, fits) in rows.items():
        wall = (b * (3 * 0.3 + 16 * 0.45) + 18 * 60.0) / 3600 / 2
        assert runs == '18' and float(eval_h) == pytest.approx(0.3, abs=0.05)
        assert float(train_h) == pytest.approx(b * 8.1 / 3600, abs=0.051)
        assert float(wall_h) == pytest.approx(wall, abs=0.051) and fits.strip() == ('yes' if wall <= 15 else 'no')
    assert 'B = 12000 steps' in out                 # 13.7 h; 14400 steps would take 16.4 h
    text = doc.read_text()
    assert text.startswith('intro\n') and text.endswith('end\n') and 'old' not in text and 'B = 12000' in text

    assert 'fastest' not in out                      # one segment per config: no spread to show

    # a second PDM segment, 0.55 s: the mean 0.5 s still allows 12000 (14.98 h); the slower alone 9600
    record(steps, 'pdm_a_seed0', 'train.json', {'segments': [{'it': 800, 'minutes': 800 * 0.55 / 60}]})
    monkeypatch.setattr(sys, 'argv', argv[:6] + ['pdm_a_seed0=800'] + argv[6:])
    budget_rule.main()
    out = capsys.readouterr().out
    assert 'B = 12000 steps' in out and 'the slowest timed segment of each config instead of their mean: ' \
        'B = 12000 / 9600.' in out

    monkeypatch.setattr(sys, 'argv', argv[:4] + ['pdm_j_seed0=3200'] + argv[6:])
    with pytest.raises(SystemExit, match='pdm_j_seed0/train.json: no training segment ends at step 3200'):
        budget_rule.main()
    monkeypatch.setattr(sys, 'argv', argv[:4] + ['pdm_j_seed0=1600'] + argv[6:])
    with pytest.raises(SystemExit, match="no step time measured for \\['ia_ssd_cpu'\\]"):
        budget_rule.main()
