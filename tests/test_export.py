"""tools/export.py: the exported detector (torch.export; AOTInductor package) predicts what Detector.predict does.

The references are ``Detector.predict`` (the eager fused model behind the dataset's own test-time pipeline) on the
bundled real KITTI frame, with seeded random weights saved as a checkpoint. Three inputs: the points ``predict``
samples for the frame (N = NUM_POINTS), and, for a config with the test-time sampling switched off, the whole raw
frame and a part of it (two more N, the range crop inside the graph).
"""
import os
import subprocess
import sys
import warnings

import numpy as np
import pytest
import torch

from conftest import load_tool
from pdmssd.api import Detector

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
export_tool = load_tool('export')   # tools/export.py, under a private module name (tools/ stays off sys.path)

BIN = os.path.join(REPO, 'tests', 'data', 'kitti', 'training', 'velodyne', '000008.bin')
CFGS = ['ia_ssd_cpu.yaml', 'pdm_ssd_cpu.yaml']
NO_SAMPLING = ['DATA_CONFIG.DATA_PROCESSOR.1.NUM_POINTS.test', '-1']   # every point in range reaches the model
BOX_TOL = 1e-4

# Run in a fresh interpreter: only torch and the custom ops, then the package on the saved inputs.
LOADER = r'''
import sys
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
'''


@pytest.fixture(scope='module', params=CFGS)
def case(request, tmp_path_factory):
    """Seeded random weights as a checkpoint; a Detector as configured and one without test-time sampling."""
    folder = tmp_path_factory.mktemp(request.param.split('.')[0])
    cfg = os.path.join(REPO, 'cfgs', 'kitti_models', request.param)
    torch.manual_seed(0)
    with warnings.catch_warnings():
        warnings.simplefilter('ignore', UserWarning)       # random initial weights: on purpose
        init = Detector(cfg)
    ckpt = str(folder / 'init.pth')
    torch.save({'model_state': init.model.state_dict()}, ckpt)
    raw = np.fromfile(BIN, dtype=np.float32).reshape(-1, 4)
    det, det_all = Detector(cfg, ckpt=ckpt), Detector(cfg, ckpt=ckpt, set_list=NO_SAMPLING)
    inputs = {'sampled': export_tool.sampled_points(det, raw, '000008').numpy(), 'raw': raw,
              'part': np.ascontiguousarray(raw[::3])}
    refs = {'sampled': det.predict(raw, frame_id='000008'), 'raw': det_all.predict(raw),
            'part': det_all.predict(inputs['part'])}
    return {'cfg': cfg, 'ckpt': ckpt, 'det': det, 'folder': folder, 'inputs': inputs, 'refs': refs}


def _assert_same(name, boxes, scores, labels, ref):
    assert boxes.shape == (len(ref['boxes']), 7), f'{name}: {boxes.shape[0]} boxes, predict gives {len(ref["boxes"])}'
    assert len(ref['boxes']) > 0, f'{name}: the reference has no box, nothing is compared'
    assert np.abs(boxes - ref['boxes']).max() <= BOX_TOL, name
    assert np.abs(scores - ref['scores']).max() <= 1e-5, name
    assert np.array_equal(labels, ref['labels']) and labels.dtype == np.int64, name


@pytest.mark.slow
def test_exported_program_matches_predict(case):
    det, inputs = case['det'], case['inputs']
    program = export_tool.export_program(det, torch.from_numpy(inputs['sampled']))
    module = program.module()
    sizes = {len(v) for v in inputs.values()}
    assert len(sizes) == 3, f'three different numbers of points expected, got {sizes}'
    for name, pts in inputs.items():
        boxes, scores, labels = (t.numpy() for t in module(torch.from_numpy(pts)))
        _assert_same(name, boxes, scores, labels, case['refs'][name])
    # a frame without any point in range: predict returns 0 boxes; the graph has nothing to run and says so
    far = np.tile(np.array([[500.0, 500.0, 0.0, 0.5]], np.float32), (8, 1))
    assert len(det.predict(far, frame_id='far')['boxes']) == 0
    with pytest.raises(RuntimeError, match='>= 1'):
        module(torch.from_numpy(far))


@pytest.mark.slow
@pytest.mark.subprocess
def test_aoti_package_in_fresh_process(case):
    folder, out = case['folder'], str(case['folder'] / 'model.pt2')
    proc = subprocess.run([sys.executable, os.path.join(REPO, 'tools', 'export.py'), '--cfg_file', case['cfg'],
                           '--ckpt', case['ckpt'], '--out', out], capture_output=True, text=True, cwd=str(folder))
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert os.path.getsize(out) > 0
    for name, pts in case['inputs'].items():
        np.save(str(folder / f'{name}.npy'), pts)
    proc = subprocess.run([sys.executable, '-c', LOADER, out, str(folder)] + list(case['inputs']),
                          capture_output=True, text=True, cwd=str(folder))
    assert proc.returncode == 0, proc.stderr[-3000:]
    got = np.load(str(folder / 'out.npz'))
    for name in case['inputs']:
        _assert_same(name, got[name + '_boxes'], got[name + '_scores'], got[name + '_labels'], case['refs'][name])


@pytest.mark.subprocess
def test_cli_needs_a_config_or_checkpoint(tmp_path):
    proc = subprocess.run([sys.executable, os.path.join(REPO, 'tools', 'export.py'), '--out',
                           str(tmp_path / 'm.pt2')], capture_output=True, text=True)
    assert proc.returncode == 1 and 'give --cfg_file, --ckpt, or both' in proc.stderr
    assert not (tmp_path / 'm.pt2').exists()
