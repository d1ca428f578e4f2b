"""tools/kitti_eval.py on prediction folders that would give silently wrong numbers: rows without a score, a wrong
or empty folder."""
import os
import re
import shutil

import numpy as np
import pytest

from conftest import load_tool
from pdmssd.datasets.kitti.eval import KittiEvalWarning
from pdmssd.datasets.kitti.eval.submission import PredictionFolderError, read_predictions, write_predictions
from pdmssd.datasets.kitti.kitti_label import read_label, write_label

DATA = os.path.join(os.path.dirname(__file__), 'data', 'eval')


@pytest.fixture
def folders(tmp_path):
    """label/ with frames 000008 and 000009 (both the bundled 000008 labels), pred/ with perfect scored boxes."""
    gt = read_label(os.path.join(DATA, '000008.txt'))
    keep = gt['name'] != 'DontCare'
    dt = {k: v[keep].copy() for k, v in gt.items()}
    dt['score'] = np.linspace(0.9, 0.4, keep.sum())
    (tmp_path / 'label').mkdir()
    for f in ('000008', '000009'):
        shutil.copy(os.path.join(DATA, '000008.txt'), tmp_path / 'label' / f'{f}.txt')
    write_predictions(tmp_path / 'pred', [dt, dt], ['000008', '000009'])
    return tmp_path, dt


def test_prediction_rows_without_score_are_an_error(folders):
    tmp_path, dt = folders
    write_label(tmp_path / 'pred' / '000009.txt', dt, with_score=False)          # 15 columns
    with pytest.raises(PredictionFolderError, match=r'\d+ prediction rows in 1 files have 15 columns.*000009.txt'):
        read_predictions(tmp_path / 'pred', ['000008', '000009'])
    cli = load_tool('kitti_eval')
    args = ['--label-dir', str(tmp_path / 'label'), '--pred-dir', str(tmp_path / 'pred'), '--classes', 'Car',
            '--no-breakdown']
    with pytest.raises(PredictionFolderError, match='--missing-score'):
        cli.main(args + ['--score-thresh', '0.3'])
    # explicitly allowed: the rows get the given score (not -1, which a --score-thresh would drop), with a warning
    with pytest.warns(KittiEvalWarning, match=r'15 columns.*scored 1.0'):
        preds, _ = read_predictions(tmp_path / 'pred', ['000008', '000009'], missing_score=1.0)
    assert np.all(preds[1]['score'] == 1.0) and len(preds[1]['score']) == len(dt['score'])


def test_folder_without_any_prediction_file_is_an_error(folders, tmp_path):
    root, _ = folders
    (tmp_path / 'empty').mkdir()
    with pytest.raises(PredictionFolderError, match=r'none of the 2 frames has a prediction file'):
        read_predictions(tmp_path / 'empty', ['000008', '000009'])
    cli = load_tool('kitti_eval')
    with pytest.raises(PredictionFolderError, match='empty: none of the 2 frames'):
        cli.main(['--label-dir', str(root / 'label'), '--pred-dir', str(tmp_path / 'empty'), '--classes', 'Car'])
    # one present file is enough: the other frame counts as "no detections" (the existing, warned behaviour)
    os.remove(root / 'pred' / '000009.txt')
    assert cli.main(['--label-dir', str(root / 'label'), '--pred-dir', str(root / 'pred'), '--classes', 'Car',
                     '--no-breakdown']) == 0


def test_a_binary_prediction_file_is_an_error_naming_it(folders):
    """A point cloud (.bin) saved under a prediction name gave a bare utf-8 decoding error."""
    root, _ = folders
    binary = root / 'pred' / '000009.txt'
    shutil.copy(os.path.join(os.path.dirname(__file__), 'data', 'kitti', 'training', 'velodyne', '000008.bin'), binary)
    cli = load_tool('kitti_eval')
    with pytest.raises(ValueError, match=rf'^{re.escape(str(binary))}: not a KITTI label text file \(byte \d+ is not'):
        cli.main(['--label-dir', str(root / 'label'), '--pred-dir', str(root / 'pred'), '--classes', 'Car'])
    shutil.copy(binary, root / 'label' / '000008.txt')                 # a binary label file too
    with pytest.raises(ValueError, match=rf"^{re.escape(str(root / 'label' / '000008.txt'))}: not a KITTI label"):
        read_label(root / 'label' / '000008.txt')
