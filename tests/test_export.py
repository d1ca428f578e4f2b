"""tools/export.py: the exported detector (torch.export; AOTInductor package) predicts what Detector.predict does,
the package refuses inputs it was not compiled for, and ``--out`` is written atomically.

The references are ``Detector.predict`` (the eager fused model behind the dataset's own test-time pipeline) on the
bundled real KITTI frame, with the trained checkpoints of the model zoo (model_zoo/*.pth with their configs) and
with seeded random weights. Inputs: the points ``predict`` samples for the frame (N = NUM_POINTS), and, for the
config with the test-time sampling switched off, the whole raw frame, a part of it, and the frame with points
added outside the range on every face and on its bounds (the range crop inside the graph, in x, y and z).
"""
import os
import resource
import signal
import stat
import subprocess
import sys
import warnings

import numpy as np
import pytest
import torch

from conftest import load_tool
from pdmssd.api import Detector
from pdmssd.utils.box_utils import mask_points_in_range

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
export_tool = load_tool('export')   # tools/export.py, under a private module name (tools/ stays off sys.path)

BIN = os.path.join(REPO, 'tests', 'data', 'kitti', 'training', 'velodyne', '000008.bin')
ZOO = os.path.join(REPO, 'model_zoo')
# (config, weights): the zoo's trained checkpoints with their own configs, and random weights of a shipped config
CASES = [('ia_ssd_cpu', 'zoo'), ('pdm_ssd_aux_cpu', 'zoo'), ('pdm_ssd_cpu', 'zoo'), ('ia_ssd_cpu', 'random')]
# also compiled (about a minute): PDM-SSD(J) holds IA-SSD's backbone and head ops and the neck's besides (every zoo
# model's exported program is checked above)
PACKAGED = [('pdm_ssd_cpu', 'zoo')]
NO_SAMPLING = ['DATA_CONFIG.DATA_PROCESSOR.1.NUM_POINTS.test', '-1']   # every point in range reaches the model
FILTER_Z = ['DATA_CONFIG.DATA_PROCESSOR.0.FILTER_Z', 'True']
BOX_TOL = 1e-4

# Run in a fresh interpreter: only torch and the custom ops, then the package on the saved inputs, then on inputs
# of the wrong shape or dtype, each of which must be refused with a RuntimeError (and leave the package usable).
LOADER = r'''
import json, sys
import numpy as np
import torch
import pdmssd.ops
others = sorted(m for m in sys.modules if m.startswith('pdmssd') and m != 'pdmssd' and not m.startswith('pdmssd.ops'))
assert not others, f'the package needs no model code, but these were imported: {others}'
run = torch._inductor.aoti_load_package(sys.argv[1])
out = {}
for name in sys.argv[3:]:
    boxes, scores, labels = run(torch.from_numpy(np.load(f'{sys.argv[2]}/{name}.npy')))
    out[name + '_boxes'], out[name + '_scores'], out[name + '_labels'] = boxes.numpy(), scores.numpy(), labels.numpy()
np.savez(f'{sys.argv[2]}/out.npz', **out)
pts = torch.from_numpy(np.load(f'{sys.argv[2]}/{sys.argv[3]}.npy'))
wrong = {f'{c} columns': torch.cat([pts, pts], 1)[:, :c].contiguous() for c in (3, 1, 2, 5, 6, 8)}
wrong.update({'(1, N, 4)': pts[None], 'float64': pts.double(), 'int32': pts.int(),
              'every other column of (N, 8)': torch.cat([pts, pts], 1)[:, ::2]})
refused = {}
for name, x in wrong.items():
    try:
        got = run(x)
        refused[name] = f'accepted: {len(got[0])} boxes'
    except RuntimeError as err:
        refused[name] = 'RuntimeError: ' + str(err).strip()
again = run(pts)[0].numpy()
refused['the right input again'] = bool(np.array_equal(again, out[sys.argv[3] + '_boxes']))
json.dump(refused, open(f'{sys.argv[2]}/refused.json', 'w'))
'''
REFUSALS = {'3 columns': 'unmatched dim value at 1, expected: 4, but got: 3',
            '1 columns': 'unmatched dim value at 1, expected: 4, but got: 1',
            '2 columns': 'unmatched dim value at 1, expected: 4, but got: 2',
            '5 columns': 'unmatched dim value at 1, expected: 4, but got: 5',
            '6 columns': 'unmatched dim value at 1, expected: 4, but got: 6',
            '8 columns': 'unmatched dim value at 1, expected: 4, but got: 8',
            '(1, N, 4)': 'dim value is too small at 0, expected it to be >= 2, but got: 1',
            'float64': 'unmatched dtype', 'int32': 'unmatched dtype',
            'every other column of (N, 8)': 'unmatched stride value at 0, expected: 4, but got: 8'}


def _cfg_and_ckpt(name, weights, folder):
    if weights == 'zoo':
        return os.path.join(ZOO, f'{name}.yaml'), os.path.join(ZOO, f'{name}.pth')
    cfg = os.path.join(REPO, 'cfgs', 'kitti_models', f'{name}.yaml')
    torch.manual_seed(0)
    with warnings.catch_warnings():
        warnings.simplefilter('ignore', UserWarning)       # random initial weights: on purpose
        init = Detector(cfg)
    ckpt = str(folder / 'init.pth')
    torch.save({'model_state': init.model.state_dict()}, ckpt)
    return cfg, ckpt


def edge_points(raw, pc_range, seed=0):
    """``raw`` plus rows outside the range beyond each of its six faces (x, y and z inside otherwise) and rows
    exactly on its x and y bounds (kept: the bounds are inclusive)."""
    rng = np.random.default_rng(seed)
    lo, hi = np.asarray(pc_range[:3], np.float32), np.asarray(pc_range[3:], np.float32)
    rows = []
    for axis in range(3):
        for bound, (a, b) in ((lo, (-3.0, -0.2)), (hi, (0.2, 3.0))):
            p = rng.uniform((5.0, -10.0, -2.5), (30.0, 10.0, 0.5), (60, 3)).astype(np.float32)   # in range
            p[:, axis] = bound[axis] + rng.uniform(a, b, 60)                                      # but this axis
            rows.append(p)
    for axis in range(2):
        for bound in (lo[axis], hi[axis]):
            p = np.tile(np.float32([20.0, 0.0, -1.0]), (20, 1))
            p[:, axis], p[:, 1 - axis] = bound, rng.uniform(lo[1 - axis] + 1, hi[1 - axis] - 1, 20)
            rows.append(p)
    extra = np.concatenate(rows)
    extra = np.c_[extra, rng.uniform(0, 1, (len(extra), 1))].astype(np.float32)
    return np.ascontiguousarray(np.concatenate([raw, extra]))


@pytest.fixture(scope='module', params=CASES, ids=[f'{w}-{n}' for n, w in CASES])
def case(request, tmp_path_factory):
    """A Detector as configured and one without test-time sampling, the inputs and their references."""
    name, weights = request.param
    folder = tmp_path_factory.mktemp(f'{weights}_{name}')
    cfg, ckpt = _cfg_and_ckpt(name, weights, folder)
    raw = np.fromfile(BIN, dtype=np.float32).reshape(-1, 4)
    det, det_all = Detector(cfg, ckpt=ckpt), Detector(cfg, ckpt=ckpt, set_list=NO_SAMPLING)
    inputs = {'sampled': export_tool.sampled_points(det, raw, '000008').numpy(), 'raw': raw,
              'part': np.ascontiguousarray(raw[::3]), 'edges': edge_points(raw, det.point_cloud_range)}
    refs = {'sampled': det.predict(raw, frame_id='000008')}
    refs.update({k: det_all.predict(inputs[k]) for k in ('raw', 'part', 'edges')})
    return {'name': name, 'weights': weights, 'cfg': cfg, 'ckpt': ckpt, 'det': det, 'folder': folder,
            'inputs': inputs, 'refs': refs}


def _assert_same(name, boxes, scores, labels, ref):
    assert boxes.shape == (len(ref['boxes']), 7), f'{name}: {boxes.shape[0]} boxes, predict gives {len(ref["boxes"])}'
    assert len(ref['boxes']) > 0, f'{name}: the reference has no box, nothing is compared'
    assert np.abs(boxes - ref['boxes']).max() <= BOX_TOL, name
    assert np.abs(scores - ref['scores']).max() <= 1e-5, name
    assert np.array_equal(labels, ref['labels']) and labels.dtype == np.int64, name


def _run_module(module, points):
    return [t.numpy() for t in module(torch.from_numpy(points))]


def test_the_crop_is_the_data_processors_rule_on_numpy_and_torch():
    """One range rule (pdmssd.utils.box_utils.mask_points_in_range) for the data processor and the graph: bounds
    inclusive on all six faces, z only with FILTER_Z."""
    r = np.float32([0, -40, -3, 70.4, 40, 1])
    pts = np.float32([[0, 0, 0], [70.4, 40, 1], [70.5, 0, 0], [-0.1, 0, 0], [1, 40.1, 0], [1, -40.1, 0],
                      [1, -40, -3], [1, 0, 1.1], [1, 0, -3.1]])
    xy = [True, True, False, False, False, False, True, True, True]
    xyz = [True, True, False, False, False, False, True, False, False]
    for use_z, want in ((False, xy), (True, xyz)):
        assert mask_points_in_range(pts, r, use_z).tolist() == want
        assert mask_points_in_range(torch.from_numpy(pts), torch.from_numpy(r), use_z).tolist() == want
    from pdmssd.datasets.processor import point_processors
    for module in (export_tool, point_processors):
        source = open(module.__file__).read()
        assert 'mask_points_in_range(' in source and '<= r[3]' not in source and '<= r[4]' not in source


@pytest.mark.slow
def test_exported_program_matches_predict(case):
    det, inputs = case['det'], case['inputs']
    module = export_tool.export_program(det, torch.from_numpy(inputs['sampled'])).module()
    sizes = {len(v) for v in inputs.values()}
    assert len(sizes) == len(inputs), f'different numbers of points expected, got {sizes}'
    for name, pts in inputs.items():
        _assert_same(name, *_run_module(module, pts), case['refs'][name])
    # a frame without any point in range: predict returns 0 boxes; the graph has nothing to run and says so
    far = np.tile(np.array([[500.0, 500.0, 0.0, 0.5]], np.float32), (8, 1))
    assert len(det.predict(far, frame_id='far')['boxes']) == 0
    with pytest.raises(RuntimeError, match='>= 1'):
        module(torch.from_numpy(far))


@pytest.mark.slow
def test_filter_z_and_the_score_threshold_are_in_the_graph():
    """A config that crops z too (FILTER_Z) and a Detector with its own score threshold: the graph does both, as
    predict does (the threshold between two scores, about half of the boxes stay; the z rows change predict's
    boxes)."""
    cfg, ckpt = _cfg_and_ckpt('ia_ssd_cpu', 'zoo', None)
    raw = np.fromfile(BIN, dtype=np.float32).reshape(-1, 4)
    det_xy = Detector(cfg, ckpt=ckpt, set_list=NO_SAMPLING)
    edges = edge_points(raw, det_xy.point_cloud_range)
    all_z = Detector(cfg, ckpt=ckpt, set_list=NO_SAMPLING + FILTER_Z).predict(edges)
    assert not np.array_equal(all_z['boxes'], det_xy.predict(edges)['boxes']), 'the z rows change nothing'
    s = np.sort(all_z['scores'])[::-1]
    k = int(np.argmax(s[len(s) // 2:-1] - s[len(s) // 2 + 1:])) + len(s) // 2   # the widest gap below the median
    assert s[k] - s[k + 1] > 1e-4                 # far from every score: package and predict round alike
    thresh = float(s[k] + s[k + 1]) / 2
    det = Detector(cfg, ckpt=ckpt, set_list=NO_SAMPLING + FILTER_Z, score_thresh=thresh)
    assert export_tool._crop_rule(det) is True and det.score_thresh == thresh
    module = export_tool.export_program(det, torch.from_numpy(edges)).module()
    for name, pts in (('edges', edges), ('raw', raw)):
        ref = det.predict(pts)
        assert 0 < len(ref['boxes']) < len(all_z['boxes']) or name == 'raw'
        _assert_same(name, *_run_module(module, pts), ref)


@pytest.mark.slow
@pytest.mark.subprocess
@pytest.mark.parametrize('name, weights', PACKAGED, ids=[f'{w}-{n}' for n, w in PACKAGED])
def test_aoti_package_in_fresh_process_and_its_input_checks(name, weights, tmp_path):
    cfg, ckpt = _cfg_and_ckpt(name, weights, tmp_path)
    raw = np.fromfile(BIN, dtype=np.float32).reshape(-1, 4)
    det, det_all = Detector(cfg, ckpt=ckpt), Detector(cfg, ckpt=ckpt, set_list=NO_SAMPLING)
    inputs = {'sampled': export_tool.sampled_points(det, raw, '000008').numpy(), 'raw': raw,
              'edges': edge_points(raw, det.point_cloud_range)}
    refs = {'sampled': det.predict(raw, frame_id='000008'), 'raw': det_all.predict(raw),
            'edges': det_all.predict(inputs['edges'])}
    out = str(tmp_path / 'model.pt2')
    proc = subprocess.run([sys.executable, os.path.join(REPO, 'tools', 'export.py'), '--cfg_file', cfg,
                           '--ckpt', ckpt, '--out', out], capture_output=True, text=True, cwd=str(tmp_path))
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert os.path.getsize(out) > 0 and [f for f in os.listdir(tmp_path) if f.endswith('.tmp')] == []
    for key, pts in inputs.items():
        np.save(str(tmp_path / f'{key}.npy'), pts)
    proc = subprocess.run([sys.executable, '-c', LOADER, out, str(tmp_path)] + list(inputs),
                          capture_output=True, text=True, cwd=str(tmp_path))
    assert proc.returncode == 0, proc.stderr[-3000:]
    got = np.load(str(tmp_path / 'out.npz'))
    for key in inputs:
        _assert_same(key, got[key + '_boxes'], got[key + '_scores'], got[key + '_labels'], refs[key])
    import json
    refused = json.load(open(tmp_path / 'refused.json'))
    assert refused.pop('the right input again') is True
    assert sorted(refused) == sorted(REFUSALS)
    for key, message in REFUSALS.items():
        assert refused[key].startswith('RuntimeError: ') and message in refused[key], (key, refused[key])


def _export_cli(*args, **kw):
    return subprocess.run([sys.executable, os.path.join(REPO, 'tools', 'export.py'), *args], capture_output=True,
                          text=True, env=dict(os.environ, OMP_NUM_THREADS='1'), **kw)


@pytest.mark.slow
@pytest.mark.subprocess
def test_a_failed_write_reports_one_line_and_keeps_the_existing_file(tmp_path):
    """A full disk, made by a file-size limit of 1 MB on the exporting process (writes beyond it fail like writes
    to a full disk); the package (about 2 MB) is written atomically, so the good file there stays as it was."""
    out = tmp_path / 'model.pt2'
    good = b'a good package of an earlier export\n' * 60000           # 2 MB: beyond the limit as well
    out.write_bytes(good)

    def limit_file_size():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)                  # the write fails (EFBIG) instead
        resource.setrlimit(resource.RLIMIT_FSIZE, (1 << 20, 1 << 20))
    proc = _export_cli('--cfg_file', os.path.join(ZOO, 'ia_ssd_cpu.yaml'), '--ckpt',
                       os.path.join(ZOO, 'ia_ssd_cpu.pth'), '--format', 'ep', '--out', str(out),
                       preexec_fn=limit_file_size)
    assert proc.returncode == 1, proc.stderr[-3000:]
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f'error: export.py: could not write {out}'), proc.stderr[-3000:]
    assert 'the file there is unchanged' in lines[0]
    assert out.read_bytes() == good and sorted(os.listdir(tmp_path)) == ['model.pt2']


@pytest.mark.subprocess
def test_out_must_be_a_regular_file(tmp_path):
    for target in ('/dev/full', str(tmp_path)):
        proc = _export_cli('--cfg_file', os.path.join(REPO, 'cfgs', 'kitti_models', 'ia_ssd_cpu.yaml'),
                           '--out', target)
        assert proc.returncode == 1 and proc.stderr.strip().splitlines() == [
            f'error: export.py: --out {target} exists and is not a regular file; give the path of a .pt2 file']
    assert stat.S_ISCHR(os.stat('/dev/full').st_mode)


@pytest.mark.subprocess
def test_cli_needs_a_config_or_checkpoint(tmp_path):
    proc = _export_cli('--out', str(tmp_path / 'm.pt2'))
    assert proc.returncode == 1 and 'give --cfg_file, --ckpt, or both' in proc.stderr
    assert not (tmp_path / 'm.pt2').exists()
