"""The zoo builder, benchmarks/model_zoo.py: the comparison of predictions with their stored expectation, the
builder's refusals on fake work folders, and (slow) a zoo built from a real quick benchmark run, checked and
documented. The committed zoo itself: tests/test_model_zoo_checkpoints.py.
"""
import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

from conftest import REPO_ROOT

sys.path.insert(0, os.path.join(REPO_ROOT, 'benchmarks'))
import accuracy_plan as plan  # noqa: E402
import model_zoo  # noqa: E402

NAMES = sorted(model_zoo.NAMES.values())


# ------------------------------------------------------------------------------------------------ the comparison
def fake_prediction(exp, num_points=None):
    """A prediction dict holding exactly the stored detections (what predict() returns, sorted by score)."""
    return {'boxes': np.array(exp['boxes'], np.float32).reshape(-1, 7), 'scores': np.array(exp['scores'], np.float32),
            'names': np.array(exp['names']), 'num_points': exp['num_points'] if num_points is None else num_points}


def synthetic_expectation():
    rng = np.random.default_rng(0)
    scores = np.array([0.9, 0.8, 0.8004, 0.5, 0.3, 0.1004, 0.09], np.float32)      # 0.8 / 0.8004: near-equal
    boxes = np.c_[rng.uniform(0, 40, (7, 2)), rng.uniform(-2, 0, 7), rng.uniform(1, 4, (7, 3)),
                  rng.uniform(-3, 3, 7)].astype(np.float32)
    order = np.argsort(-scores, kind='stable')
    names = np.array(['Car', 'Car', 'Car', 'Pedestrian', 'Cyclist', 'Car', 'Car'])
    return model_zoo.expectation({'boxes': boxes[order], 'scores': scores[order], 'names': names[order],
                                  'num_points': 1234})


def test_expectation_keeps_the_detections_above_the_floor():
    exp = synthetic_expectation()
    assert exp['cut'] == model_zoo.SCORE_FLOOR and len(exp['scores']) == 6 and min(exp['scores']) > 0.1


def test_comparison_tolerates_rounding_swapped_ties_and_the_floor():
    exp = synthetic_expectation()
    pred = fake_prediction(exp)
    assert model_zoo.compare_prediction(exp, pred) == []
    noisy = fake_prediction(exp)
    noisy['boxes'] += np.float32(2e-3)
    noisy['scores'] += np.float32(-4e-4)                 # 0.1004 -> 0.1000: still at the floor
    assert model_zoo.compare_prediction(exp, noisy) == []
    swapped = fake_prediction(exp)
    swapped['scores'][[1, 2]] = swapped['scores'][[2, 1]]       # the near-equal 0.8004 / 0.8 change places
    assert model_zoo.compare_prediction(exp, swapped) == []
    dropped = {k: (v[:-1] if k != 'num_points' else v) for k, v in pred.items()}    # the 0.1004 one falls out
    assert model_zoo.compare_prediction(exp, dropped) == []
    new = fake_prediction(exp)                           # a detection just above the floor comes in
    new['boxes'], new['scores'] = np.r_[new['boxes'], new['boxes'][:1] + 5], np.r_[new['scores'], 0.1005]
    new['names'] = np.append(new['names'], 'Car')
    assert model_zoo.compare_prediction(exp, new) == []


def test_comparison_reports_a_real_change():
    exp = synthetic_expectation()
    moved = fake_prediction(exp)
    moved['boxes'][0, 0] += 0.05                         # 5 cm: a changed decoding, not rounding
    diffs = model_zoo.compare_prediction(exp, moved)
    assert len(diffs) == 2 and 'not found' in diffs[0] and 'new detection' in diffs[1]
    turned = fake_prediction(exp)
    turned['boxes'][1, 6] += 0.1
    assert 'not found' in model_zoo.compare_prediction(exp, turned)[0]
    rescored = fake_prediction(exp)
    rescored['scores'][3] -= 0.01
    assert 'not found' in model_zoo.compare_prediction(exp, rescored)[0]
    renamed = fake_prediction(exp)
    renamed['names'][0] = 'Pedestrian'
    assert model_zoo.compare_prediction(exp, renamed)
    lost = {k: (v[1:] if k != 'num_points' else v) for k, v in fake_prediction(exp).items()}
    assert any('not found' in d for d in model_zoo.compare_prediction(exp, lost))
    extra = fake_prediction(exp)
    extra['boxes'], extra['scores'] = np.r_[extra['boxes'][:1] + 5, extra['boxes']], np.r_[0.95, extra['scores']]
    extra['names'] = np.append(['Car'], extra['names'])
    assert any('new detection' in d for d in model_zoo.compare_prediction(exp, extra))
    assert 'points in range' in model_zoo.compare_prediction(exp, fake_prediction(exp, num_points=1233))[0]
    flipped = fake_prediction(exp)                        # heading across +-pi is the same box
    flipped['boxes'][2, 6] = flipped['boxes'][2, 6] + 2 * np.pi
    assert model_zoo.compare_prediction(exp, flipped) == []


# ------------------------------------------------------------------------------------------------ the builder
def fake_work_folder(tmp_path, finished=()):
    """``model_zoo.benchmark_ctx`` of an accuracy --quick work folder in ``tmp_path`` where the specs named in
    ``finished`` have every file a finished run has (a checkpoint file that is never read)."""
    from accuracy_plan import MAIN, write_json
    args = model_zoo.parse_args(['--quick', '--out', str(tmp_path / 'acc'), '--zoo-dir', str(tmp_path / 'zoo'),
                                 '--doc', str(tmp_path / 'zoo.md')])
    ctx = model_zoo.benchmark_ctx(args)
    for spec in MAIN:
        if spec.name not in finished:
            continue
        rdir = ctx.result_dir(spec, 0)
        write_json(os.path.join(rdir, 'train.json'), {'segments': [{'it': ctx.total_steps}], 'done': True})
        for name in ('final.json', 'real_split.json'):
            write_json(os.path.join(rdir, name), {})
        ckpt = os.path.join(ctx.train_dir(spec, 0), 'ckpt', f'checkpoint_epoch_{ctx.epochs}.pth')
        os.makedirs(os.path.dirname(ckpt))
        open(ckpt, 'wb').close()
    return args, ctx


def test_builder_refuses_an_unfinished_run_and_writes_nothing(tmp_path):
    from accuracy_plan import MAIN, write_json
    args, ctx = fake_work_folder(tmp_path, finished=('ia_ssd', 'pdm_j'))
    with pytest.raises(SystemExit, match=r'pdm_a_seed0 is not finished: missing training .*train\.json.*final '
                                         r'checkpoint.*final\.json.*real_split\.json'):
        model_zoo.build_zoo(args)
    write_json(os.path.join(ctx.result_dir(MAIN[1], 0), 'train.json'), {'segments': [{'it': 2}], 'done': False})
    with pytest.raises(SystemExit, match='pdm_a_seed0 is not finished'):
        model_zoo.build_zoo(args)
    os.remove(os.path.join(ctx.result_dir(MAIN[0], 0), 'real_split.json'))       # trained, evaluation not complete
    with pytest.raises(SystemExit, match=r'ia_ssd_seed0 is not finished: missing the evaluation .*real_split'):
        model_zoo.build_zoo(args)
    assert not os.path.exists(tmp_path / 'zoo') and not os.path.exists(tmp_path / 'zoo.md')
    assert [f for f in os.listdir(tmp_path) if f.startswith('.model_zoo_build_')] == []


def test_provenance_names_the_invocation_and_thread_layout_that_trained_the_run(tmp_path):
    from accuracy_plan import MAIN, run_invocations, thread_layouts, train_record, write_json
    _, ctx = fake_work_folder(tmp_path, finished=('pdm_j',))
    spec = MAIN[2]
    inv = [{'started': '2026-01-01T10:00:00', 'minutes': 30.0, 'commit': 'aaa', 'jobs': 2, 'omp_threads': '1'},
           {'started': '2026-01-02T10:00:00', 'minutes': 30.0, 'commit': 'bbb', 'jobs': 1, 'omp_threads': None}]
    write_json(os.path.join(ctx.work, 'invocations.json'), inv)
    open(os.path.join(ctx.train_dir(spec, 0), 'log_train_20260102-101500.txt'), 'w').close()   # in the second
    used = run_invocations(ctx.work, ctx.train_dir(spec, 0))
    assert [r['commit'] for r in used] == ['bbb']
    assert thread_layouts(train_record(ctx, spec, 0), used) == ['1×unset']
    segs = [{'it': 3, 'jobs': 2, 'threads': 1}, {'it': ctx.total_steps, 'jobs': 2, 'threads': 1}]
    write_json(os.path.join(ctx.result_dir(spec, 0), 'train.json'), {'segments': segs, 'done': True})
    assert thread_layouts(train_record(ctx, spec, 0), used) == ['2×1']     # recorded per segment


def test_builder_defaults_are_the_campaign_work_folder():
    from accuracy_plan import REPO
    ctx = model_zoo.benchmark_ctx(model_zoo.parse_args([]))
    assert ctx.work == os.path.join(REPO, 'output', 'accuracy', f'full_1200f_{plan.FULL.steps}steps')
    assert ctx.total_steps == plan.FULL.steps


@pytest.mark.slow
@pytest.mark.subprocess
def test_zoo_built_from_a_quick_benchmark_run_checks_and_documents_itself(tmp_path):
    env = {**os.environ, 'OMP_NUM_THREADS': '1'}
    acc = subprocess.run([sys.executable, os.path.join(REPO_ROOT, 'benchmarks', 'accuracy.py'), '--quick', '--models',
                          'ia_ssd', 'pdm_a', 'pdm_j', '--out', str(tmp_path / 'acc')], env=env, capture_output=True,
                         text=True, timeout=600)
    assert acc.returncode == 0, acc.stdout[-2000:] + acc.stderr[-2000:]
    zoo, doc = tmp_path / 'zoo', tmp_path / 'model_zoo.md'
    os.makedirs(zoo)
    shutil.copy(os.path.join(REPO_ROOT, 'model_zoo', 'expected.json'), zoo / 'expected.json')   # the zoo replaced
    shipped = json.load(open(zoo / 'expected.json'))
    argv = ['--quick', '--out', str(tmp_path / 'acc'), '--zoo-dir', str(zoo), '--doc', str(doc)]
    exp = model_zoo.main(argv)
    assert sorted(os.listdir(zoo)) == sorted(['expected.json'] + [n + e for n in NAMES for e in ('.pth', '.yaml')])
    old = exp['previous']['models']['pdm_ssd_cpu']          # the replaced zoo's numbers are kept, and shown
    assert old['real_split'] == shipped['models']['pdm_ssd_cpu']['real_split']
    assert 'previous zoo (generator v' in doc.read_text()
    assert model_zoo.main(argv)['previous'] == exp['previous']      # a rebuild keeps them, not itself
    model_zoo.main(argv[:3] + ['--zoo-dir', str(zoo), '--check'])
    text = doc.read_text()
    assert text.startswith('# Model zoo') and 'benchmarks/model_zoo.py --out' in text
    assert all(f'--models {s} --seeds 0' in text for s in model_zoo.NAMES)
    assert exp['models']['pdm_ssd_cpu']['provenance']['layout'][0].startswith('1×')
