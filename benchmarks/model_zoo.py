"""Model zoo: the final checkpoints of seed 0 of the accuracy benchmark's three main models, ready for inference.

    OMP_NUM_THREADS=1 python benchmarks/model_zoo.py            # from the benchmark's runs in output/accuracy
    python benchmarks/model_zoo.py --check                       # re-run every zoo checkpoint, compare expected.json
    python benchmarks/model_zoo.py --quick --out /tmp/q --zoo-dir /tmp/q/zoo --doc /tmp/q/model_zoo.md   # smoke

``--out`` / ``--steps`` / ``--quick`` name the work folder of ``benchmarks/accuracy.py`` exactly as they do there.
The seed is fixed (0): a zoo model is chosen by seed, never by its score. A run that is not finished (trained,
``final.json`` and ``real_split.json`` written) stops the build before anything is written.

Writes into ``--zoo-dir`` (default model_zoo/): ``<name>.pth`` (OpenPCDet checkpoint layout, weights and config,
no optimizer / scheduler / RNG state), ``<name>.yaml`` (the resolved config the run was trained with, no
``_BASE_CONFIG_``: loads as ``--cfg_file`` from any working directory), ``expected.json`` (sha256, size,
provenance, and the predictions on the bundled real frame 000008 that ``--check`` and tests/test_model_zoo.py
compare with); and ``--doc`` (default docs/model_zoo.md).
"""
import argparse
import hashlib
import os
import shutil
import sys
import tempfile

import numpy as np

BENCH = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, BENCH)
from accuracy_plan import MAIN, REPO, read_json, recipe_sets, write_json  # noqa: E402

NAMES = {'ia_ssd': 'ia_ssd_cpu', 'pdm_a': 'pdm_ssd_aux_cpu', 'pdm_j': 'pdm_ssd_cpu'}   # spec name -> zoo name
SEED = 0
FRAME = '000008'           # tests/data/kitti: the bundled real KITTI frame
SCORE_FLOOR = 0.1          # detections below this score are not stored (the many low-score boxes say little)
MAX_BOXES = 30             # the highest-scoring detections stored per checkpoint
SCORE_ATOL = 1e-3          # tolerances that survive another thread count / machine (float rounding), not a change
BOX_ATOL = 1e-2            # metres for centre and size, radians for the heading
TRAINING_ONLY = ('optimizer_state', 'scheduler_state', 'scaler_state', 'rng_state', 'data_state', 'nan_guard')


def rel(path):
    """``path`` relative to the repository when inside it (what the docs and expected.json show)."""
    path = os.path.abspath(path)
    return os.path.relpath(path, REPO) if path.startswith(REPO + os.sep) else path


def sha256_of(path):
    h = hashlib.sha256()
    with open(path, 'rb') as f:
        for block in iter(lambda: f.read(1 << 20), b''):
            h.update(block)
    return h.hexdigest()


# ------------------------------------------------------------------------------------------------ predictions
def frame_points():
    """(N, 4) points of the bundled real frame in the camera field of view (the KITTI configs train on it only),
    read like the real split of the benchmark (``sim_to_real.load_frame``)."""
    import sim_to_real
    return sim_to_real.load_frame(sim_to_real.REAL_ROOT, FRAME)[0]


def predict(det, points=None):
    """``det.predict`` (an ``api.Detector``) on the bundled real frame."""
    return det.predict(frame_points() if points is None else points, frame_id=FRAME)


def expectation(pred):
    """The stored form of a prediction: its ``MAX_BOXES`` best detections with score >= ``SCORE_FLOOR``, and
    ``cut``, the lowest score a detection needs to be in that list (a kept detection whose score is within
    ``SCORE_ATOL`` of ``cut`` may fall out of it after float rounding, and one just below may come in)."""
    keep = np.flatnonzero(pred['scores'] >= SCORE_FLOOR)[:MAX_BOXES]       # predictions are sorted by score
    cut = SCORE_FLOOR if len(keep) < MAX_BOXES else max(SCORE_FLOOR, float(pred['scores'][keep[-1]]))
    return {'frame': FRAME, 'num_points': int(pred['num_points']), 'detections': int(len(pred['scores'])),
            'score_floor': SCORE_FLOOR, 'cut': round(cut, 6),
            'boxes': [[round(float(v), 5) for v in pred['boxes'][i]] for i in keep],
            'scores': [round(float(pred['scores'][i]), 6) for i in keep],
            'names': [str(pred['names'][i]) for i in keep]}


def box_difference(a, b):
    """Largest absolute difference of two (7,) LiDAR boxes; the heading difference taken modulo 2 pi."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    dh = abs((a[6] - b[6] + np.pi) % (2 * np.pi) - np.pi)
    return float(max(np.abs(a[:6] - b[:6]).max(), dh))


def _box_text(box):
    return '[' + ', '.join(f'{float(v):.3f}' for v in box) + ']'


def compare_prediction(exp, pred):
    """Differences (list of lines; empty: the same) between an :func:`expectation` and a new prediction.

    Detections are paired by class, score (within ``SCORE_ATOL``) and box (within ``BOX_ATOL``), not by rank, so
    that near-equal scores may swap places. A stored detection without a partner, or a new one with a score at
    least ``cut + SCORE_ATOL`` and no stored partner, is a difference; within ``SCORE_ATOL`` of ``cut`` either
    may happen through rounding alone."""
    out = []
    if int(pred['num_points']) != exp['num_points']:
        out.append(f'points in range: {int(pred["num_points"])}, expected {exp["num_points"]}')
    cut = exp['cut']
    cand = [i for i in range(len(pred['scores'])) if pred['scores'][i] >= cut - SCORE_ATOL]
    used = set()
    for box, score, name in zip(exp['boxes'], exp['scores'], exp['names']):
        close = [(box_difference(box, pred['boxes'][i]), i) for i in cand
                 if i not in used and pred['names'][i] == name and abs(pred['scores'][i] - score) <= SCORE_ATOL]
        close = [c for c in close if c[0] <= BOX_ATOL]
        if close:
            used.add(min(close)[1])
            continue
        if score >= cut + SCORE_ATOL:
            same = [(box_difference(box, pred['boxes'][i]), i) for i in cand if pred['names'][i] == name]
            near = (f'; nearest {name}: score {pred["scores"][min(same)[1]]:.4f}, box differs by {min(same)[0]:.4f}'
                    if same else f'; no {name} detection')
            out.append(f'expected {name} score {score:.4f} box {_box_text(box)} not found (tolerances: score '
                       f'{SCORE_ATOL:g}, box {BOX_ATOL:g})' + near)
    for i in cand:
        if i not in used and pred['scores'][i] >= cut + SCORE_ATOL:
            out.append(f'new detection {pred["names"][i]} score {pred["scores"][i]:.4f} box '
                       f'{_box_text(pred["boxes"][i])} not in the expectation')
    return out


def check_entry(zoo_dir, entry, points=None):
    """Differences of one expected.json entry: sha256 and size of the .pth, then the predictions of the
    checkpoint (safe loader) built from the zoo's yaml on the real frame."""
    from pdmssd.api import Detector
    pth, yml = os.path.join(zoo_dir, entry['checkpoint']), os.path.join(zoo_dir, entry['config'])
    for path in (pth, yml):
        if not os.path.isfile(path):
            return [f'{path}: missing (listed in {os.path.join(zoo_dir, "expected.json")})']
    out = []
    if os.path.getsize(pth) != entry['bytes'] or sha256_of(pth) != entry['sha256']:
        out.append(f'{pth}: sha256 / size differ from expected.json (another file than the one measured)')
    det = Detector(yml, ckpt=pth, device='cpu')
    return out + compare_prediction(entry['prediction'], predict(det, points))


def check_zoo(zoo_dir):
    """``--check``: every entry of ``<zoo_dir>/expected.json``; prints the differences, SystemExit if any."""
    exp = read_json(os.path.join(zoo_dir, 'expected.json'))
    if not exp or not exp.get('models'):
        raise SystemExit(f'{os.path.join(zoo_dir, "expected.json")}: missing or empty; build the zoo first '
                         f'(python benchmarks/model_zoo.py)')
    points, bad = frame_points(), 0
    for name, entry in exp['models'].items():
        diffs = check_entry(zoo_dir, entry, points)
        bad += bool(diffs)
        print(f'{name}: ' + ('matches expected.json' if not diffs else f'{len(diffs)} difference(s)'))
        for d in diffs:
            print('  ' + d)
    if bad:
        raise SystemExit(f'{bad} of {len(exp["models"])} zoo checkpoint(s) differ from {zoo_dir}/expected.json')


# ------------------------------------------------------------------------------------------------ building
def benchmark_ctx(args):
    """The ``Ctx`` of the accuracy benchmark's work folder named by ``--out`` / ``--steps`` / ``--quick``."""
    import accuracy
    from accuracy_plan import make_ctx
    argv = ['--out', args.out] + (['--quick'] if args.quick else []) + \
        (['--steps', str(args.steps)] if args.steps else [])
    return make_ctx(accuracy.parse_args(argv))


def finished_run(ctx, spec):
    """(final checkpoint path, final.json, real_split.json) of ``spec`` at seed 0; SystemExit naming the run and
    what is missing unless it is finished."""
    from accuracy_plan import checkpoints, train_record
    run, rdir = ctx.run_id(spec, SEED), ctx.result_dir(spec, SEED)
    rec, final = train_record(ctx, spec, SEED), checkpoints(ctx, spec, SEED).get(ctx.total_steps)
    missing = [what for what, ok in (
        (f'training to step {ctx.total_steps} ({os.path.join(rdir, "train.json")} done)', rec['done']),
        (f'the final checkpoint (step {ctx.total_steps}) in {os.path.join(ctx.train_dir(spec, SEED), "ckpt")}',
         final is not None),
        *((f'the evaluation {os.path.join(rdir, n)}', os.path.isfile(os.path.join(rdir, n)))
          for n in ('final.json', 'real_split.json'))) if not ok]
    if missing:
        raise SystemExit(f'{run} is not finished: missing ' + '; '.join(missing) + f'. Finish it with the '
                         f'benchmark (python benchmarks/accuracy.py ... --out {rel(ctx.out)}); no zoo was written.')
    return final, read_json(os.path.join(rdir, 'final.json')), read_json(os.path.join(rdir, 'real_split.json'))


def inference_checkpoint(ckpt):
    """The training checkpoint dict without what only resuming needs (optimizer, schedule, RNG and data state):
    the keys stay, as None, so the layout is OpenPCDet's and ``--ckpt`` resume refuses it with a clear message."""
    return {k: (None if k in TRAINING_ONLY else v) for k, v in ckpt.items()}


def check_config(yaml_path, ckpt, spec, pth):
    """Fail unless the written yaml is the checkpoint's config (same hash), the benchmark's config of ``spec``
    outside the schedule, and builds the same model: the same predictions from the yaml as from the config
    stored in the checkpoint, on two calls (determinism). Returns the prediction."""
    from pdmssd.api import Detector
    from pdmssd.config import load_config
    from pdmssd.train.checkpoint import config_differences, config_hash
    from accuracy_plan import spec_cfg
    if config_hash(load_config(yaml_path)) != ckpt['cfg_hash']:
        raise SystemExit(f'{yaml_path}: does not load to the config of {pth} (hash {ckpt["cfg_hash"]})')
    diffs = [d for d in config_differences(ckpt['cfg'], spec_cfg(spec)) if not d.startswith('OPTIMIZATION.')]
    if diffs:
        raise SystemExit(f'{pth}: trained with another config than the benchmark\'s {spec.name}: ' + '; '.join(diffs))
    points = frame_points()
    preds = [predict(Detector(yaml_path, ckpt=pth), points) for _ in range(2)] + \
        [predict(Detector(None, ckpt=pth), points)]
    for p in preds[1:]:
        for k in ('boxes', 'scores', 'labels'):
            if not np.array_equal(p[k], preds[0][k]):
                raise SystemExit(f'{pth}: predictions on {FRAME} differ between calls or between {yaml_path} and '
                                 f'the stored config ({k})')
    return preds[0]


def provenance(ctx, spec, ckpt, pth):
    from pdmssd.datasets.synthetic.generate import dataset_generator_version
    from accuracy_plan import run_invocations, segment_commits, thread_layouts, train_record
    s, inv, rec = ctx.scale, run_invocations(ctx.work, ctx.train_dir(spec, SEED)), train_record(ctx, spec, SEED)
    layouts = thread_layouts(rec, inv)
    return {'run': ctx.run_id(spec, SEED), 'seed': SEED, 'steps': int(ckpt['it']), 'epochs': int(ckpt['epoch']),
            'source_checkpoint': rel(pth), 'shipped_config': rel(spec.cfg_file),
            'set': recipe_sets() + list(spec.sets),
            'data': {'folder': rel(ctx.data_dir), 'generator_version': dataset_generator_version(ctx.data_dir),
                     'seed': s.data_seed, 'train_frames': s.train_frames, 'val_frames': s.val_frames,
                     'lidar_columns': s.lidar_columns},
            'code_version': ckpt.get('version'), 'torch_version': ckpt.get('torch_version'),
            'commits': segment_commits(rec), 'layout': layouts, 'invocations': inv,
            'reproduce': reproduce_command(ctx, spec)}


def reproduce_command(ctx, spec):
    """The accuracy.py command that trains and evaluates this one run again, into its own folder (so that it
    neither rewrites docs/results.md nor finds the finished run)."""
    out = 'output/zoo_reproduce'
    steps = [] if ctx.args.quick and ctx.args.steps is None else ['--steps', str(ctx.scale.steps)]
    return ' '.join(['OMP_NUM_THREADS=1', 'python', 'benchmarks/accuracy.py'] + (['--quick'] if ctx.args.quick else [])
                    + steps + ['--models', spec.name, '--seeds', str(SEED), '--out', out, '--report',
                               f'{out}/{spec.name}_results.md'])


def previous_zoo(zoo_dir, models):
    """What the new ``expected.json`` keeps of the zoo it replaces: its numbers (``synthetic_val``, ``real_split``,
    the data it trained on) under ``previous``, so docs/model_zoo.md shows them beside the new ones. A rebuild of
    the same checkpoints (same sha256) keeps the old file's own ``previous``. None without an old zoo."""
    old = read_json(os.path.join(zoo_dir, 'expected.json'))
    if not old or not old.get('models'):
        return None
    if {n: m['sha256'] for n, m in old['models'].items()} == {n: m['sha256'] for n, m in models.items()}:
        return old.get('previous')
    return {'command': old.get('command'),
            'models': {n: {'label': m['label'], 'data': m['provenance']['data'], 'steps': m['provenance']['steps'],
                           'synthetic_val': m['synthetic_val'], 'real_split': m['real_split']}
                       for n, m in old['models'].items()}}


def build_zoo(args):
    """Check the three runs, then write the zoo into a staging folder, verify it, and move it into place."""
    from pdmssd.train.checkpoint import atomic_torch_save, load_checkpoint_file
    from pdmssd.config import resolve_config, save_config
    ctx = benchmark_ctx(args)
    runs = [(spec, *finished_run(ctx, spec)) for spec in MAIN]          # all checked before anything is written
    zoo = os.path.abspath(args.zoo_dir)
    os.makedirs(os.path.dirname(zoo), exist_ok=True)
    stage = tempfile.mkdtemp(prefix='.model_zoo_build_', dir=os.path.dirname(zoo))
    try:
        models = {}
        for spec, final, final_json, real_json in runs:
            name = NAMES[spec.name]
            ckpt = load_checkpoint_file(final)
            pth, yml = os.path.join(stage, f'{name}.pth'), os.path.join(stage, f'{name}.yaml')
            atomic_torch_save(inference_checkpoint(ckpt), pth)
            save_config(resolve_config(ckpt['cfg'], source=final), yml)
            pred = check_config(yml, load_checkpoint_file(pth), spec, pth)
            models[name] = {'label': spec.label, 'spec': spec.name, 'checkpoint': f'{name}.pth',
                            'config': f'{name}.yaml', 'bytes': os.path.getsize(pth), 'sha256': sha256_of(pth),
                            'provenance': provenance(ctx, spec, ckpt, final), 'prediction': expectation(pred),
                            'synthetic_val': final_json['metrics'], 'real_split': real_json['real_split']['ap']}
            print(f'  {name}: {spec.label}, step {ckpt["it"]}, {models[name]["bytes"] / 1e6:.2f} MB, '
                  f'{len(models[name]["prediction"]["scores"])} stored detections on {FRAME}', flush=True)
        exp = {'written_by': 'benchmarks/model_zoo.py', 'command': build_command(args),
               'frame': f'tests/data/kitti/training/velodyne/{FRAME}.bin, camera field of view',
               'tolerances': {'score': SCORE_ATOL, 'box': BOX_ATOL}, 'models': models}
        previous = previous_zoo(zoo, models)
        if previous:
            exp['previous'] = previous
        write_json(os.path.join(stage, 'expected.json'), exp)
        os.makedirs(zoo, exist_ok=True)
        for f in sorted(os.listdir(stage)):
            os.chmod(os.path.join(stage, f), 0o644)
            os.replace(os.path.join(stage, f), os.path.join(zoo, f))
    finally:
        shutil.rmtree(stage, ignore_errors=True)
    return exp


def build_command(args):
    return ' '.join(['OMP_NUM_THREADS=1', 'python', 'benchmarks/model_zoo.py', '--out', rel(args.out)]
                    + (['--quick'] if args.quick else []) + (['--steps', str(args.steps)] if args.steps else []))


# ------------------------------------------------------------------------------------------------ docs/model_zoo.md
REAL_COLS = [('Car', '3D strict', 'Car 3D @0.7'), ('Car', 'BEV strict', 'Car BEV @0.7'),
             ('Car', '3D loose', 'Car 3D @0.5'), ('Car', 'BEV loose', 'Car BEV @0.5'),
             ('Pedestrian', '3D strict', 'Ped. 3D @0.5'), ('Cyclist', '3D strict', 'Cyc. 3D @0.5')]


def doc_lines(exp, zoo_dir):
    """docs/model_zoo.md from expected.json (everything in it is a number the builder wrote there)."""
    from accuracy_report import HEAD_KEYS, fmt1, md_table
    z = rel(zoo_dir)
    models = exp['models']
    first = next(iter(models.values()))['provenance']
    L = ['# Model zoo', '',
         f'_Written by `benchmarks/model_zoo.py` (`{exp["command"]}`); do not edit by hand._', '',
         'The final checkpoints of **seed 0** of the three main models of the synthetic accuracy benchmark '
         '(docs/results.md, docs/benchmark.md), chosen by seed, never by score. CPU-sized configs, trained on '
         'synthetic KITTI-format frames only. Each `.pth` is in OpenPCDet\'s checkpoint layout (`model_state`, '
         '`epoch`, `it`, `version`, plus the config `cfg`) and loads with the safe loader; it holds no optimizer '
         'state, so it is for inference (to train on from one: `tools/train.py --pretrained_model`). Each `.yaml` is '
         'the full config it was trained with (the shipped config with the benchmark\'s `--set` overrides, '
         'resolved: no `_BASE_CONFIG_`).', '',
         '## Run one', '', '```bash',
         f'python tools/demo.py --ckpt {z}/pdm_ssd_cpu.pth --cfg_file {z}/pdm_ssd_cpu.yaml \\',
         '    --data_path tests/data/kitti_real/training/velodyne --vis --out_dir output/zoo_demo',
         f'python tools/test.py --cfg_file {z}/pdm_ssd_cpu.yaml --ckpt {z}/pdm_ssd_cpu.pth --data_path DATA',
         f'python benchmarks/model_zoo.py --check          # the zoo still predicts what {z}/expected.json says',
         '```', '', '```python', 'from pdmssd.api import Detector',
         f"det = Detector('{z}/pdm_ssd_cpu.yaml', ckpt='{z}/pdm_ssd_cpu.pth', device='cpu')",
         "out = det.predict('tests/data/kitti/training/velodyne/000008.bin')   # boxes (K, 7), scores, names",
         '```', '',
         '## Checkpoints', '']
    L += md_table(['file', 'model', 'shipped config + overrides', 'steps', 'size', 'sha256'],
                  [[f'`{n}.pth` / `{n}.yaml`', m['label'], f'`{m["provenance"]["shipped_config"]}` with '
                    f'`--set {" ".join(m["provenance"]["set"])}`', m['provenance']['steps'],
                    f'{m["bytes"] / 1e6:.2f} MB', f'`{m["sha256"][:16]}…`'] for n, m in models.items()])
    d = first['data']
    L += ['', f'Data: `{d["folder"]}`, synthetic generator version {d["generator_version"]}, data seed {d["seed"]}, '
              f'{d["train_frames"]} train / {d["val_frames"]} val frames, {d["lidar_columns"]} LiDAR columns; '
              f'training seed {SEED}.', '',
          '## Synthetic val split', '', 'KITTI metric on the synthetic val frames (`final.json` of each run), '
          'moderate AP_R40 in %; strict IoU: Car 0.7, Pedestrian / Cyclist 0.5.', '']
    prev = exp.get('previous', {}).get('models', {})
    was = {n: f'{p["label"]}, previous zoo (generator v{p["data"]["generator_version"]}, {p["steps"]} steps)'
           for n, p in prev.items()}
    if prev:
        L += ['The previous zoo\'s rows (its own `expected.json`, kept by the builder) are beside each model: its '
              'synthetic val frames came from its own generator version, so only the real frames compare like '
              'with like.', '']
    L += md_table(['model'] + [f'{h}' for h, _ in HEAD_KEYS],
                  [[label] + [fmt1(m['synthetic_val'].get(k)) for _, k in HEAD_KEYS]
                   for n, m0 in models.items()
                   for label, m in [(m0['label'], m0)] + ([(was[n], prev[n])] if n in prev else [])])
    ceil = ', '.join(f'{c} {a["moderate_positives"]} (ceiling {a["ap_ceiling"]:.1f})'
                     for c, a in next(iter(models.values()))['real_split'].items())
    L += ['', '## Real KITTI frames', '', f'The real validation split (tests/data/kitti_real, never used to train or '
          f'choose anything; `real_split.json` of each run), camera field of view, moderate AP_R40 in %. Moderate '
          f'positives and the AP ceiling (n − 1)/40 they allow: {ceil}. All eleven frames, so that the previous '
          f'zoo\'s rows compare like with like; two of them (000008, 000010) calibrated the generator\'s z '
          f'conventions, so the AP that leaves them out, with the box-error table, is docs/sim_to_real.md\'s.', '']
    L += md_table(['model'] + [h for _, _, h in REAL_COLS],
                  [[label] + [fmt1(m['real_split'].get(c, {}).get(k)) for c, k, _ in REAL_COLS]
                   for n, m0 in models.items()
                   for label, m in [(m0['label'], m0)] + ([(was[n], prev[n])] if n in prev else [])])
    L += ['', '## Provenance and reproduction', '',
          'A different jobs × threads layout changes the float rounding and with it the training trajectory '
          '(by about as much as a seed does), so a re-run matches these numbers only on the same layout.', '']
    for n, m in models.items():
        p = m['provenance']
        L += [f'- `{n}` ({m["label"]}, run `{p["run"]}`): trained by code {p["code_version"]} (the checkpoint\'s '
              f'record of the commit its training process started on), torch {p["torch_version"]}, layout '
              f'{"; ".join(p["layout"])}. Reproduce: `{p["reproduce"]}`']
    return L + ['']


def write_doc(lines, path):
    """Write ``path`` atomically."""
    path = os.path.abspath(path)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=os.path.dirname(path), suffix='.tmp')
    with os.fdopen(fd, 'w') as f:
        f.write('\n'.join(lines))
    os.chmod(tmp, 0o644)
    os.replace(tmp, path)
    return path


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split('\n')[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('--out', default=os.path.join(REPO, 'output', 'accuracy'),
                   help='the accuracy benchmark\'s --out (data, runs and cached results)')
    p.add_argument('--steps', type=int, default=None, help='the benchmark\'s --steps (default: its own, the '
                   'budget of docs/results.md; with --quick: the quick scale\'s)')
    p.add_argument('--quick', action='store_true', help='the work folder of accuracy.py --quick')
    p.add_argument('--zoo-dir', default=os.path.join(REPO, 'model_zoo'), help='where the zoo goes')
    p.add_argument('--doc', default=os.path.join(REPO, 'docs', 'model_zoo.md'), help='the zoo\'s page')
    p.add_argument('--check', action='store_true', help='do not build: run every zoo checkpoint on the real frame '
                   'and compare with <zoo-dir>/expected.json')
    return p.parse_args(argv)


def main(argv=None):
    args = parse_args(argv)
    if args.check:
        return check_zoo(args.zoo_dir)
    exp = build_zoo(args)
    doc = write_doc(doc_lines(exp, args.zoo_dir), args.doc)
    print(f'model zoo: {len(exp["models"])} checkpoints in {args.zoo_dir}; page {doc}')
    return exp


if __name__ == '__main__':
    main()
