"""Class names against the labels of the training infos: a name that matches no label stops training before its
first step, naming the names that exist; a valid type without labels and a label of an unknown type (``car``: KITTI
types are case-sensitive) are warnings naming the label files."""
import logging
import os
import shutil

import pytest

from conftest import REPO_ROOT, load_tool
from pdmssd.config import ConfigError, load_config
from pdmssd.train.runs import build_dataset

CFG = os.path.join(REPO_ROOT, 'cfgs', 'kitti_models', 'ia_ssd_cpu.yaml')
LOG = logging.getLogger('pdmssd.test_class_names')
NO_PLANES = ['DATA_CONFIG.DATA_AUGMENTOR.AUG_CONFIG_LIST.0.USE_ROAD_PLANE', 'False']   # the frame has no planes file


@pytest.mark.parametrize('names, match', [
    ('[1, 2, 3]', r"CLASS_NAMES \[1, 2, 3\]: no label of the train infos .*kitti_infos_train\.pkl'\] is named 1, 2, 3; "
                  r"the labels there: Car \(1 frames\); the dataset's types: \['Car', 'Pedestrian'"),
    ("['Cars', 'Pedestrian', 'Cyclist']", r"no label .* is named 'Cars' \(did you mean 'Car'\?\); the labels"),
    ("['car']", r"CLASS_NAMES \['car'\]: no label .* is named 'car' \(did you mean 'Car'\?\)"),
])
def test_class_names_that_match_no_label_stop_before_training(kitti_frame_root, names, match):
    cfg = load_config(CFG, ['CLASS_NAMES', names, *NO_PLANES])
    with pytest.raises(ConfigError, match=match):
        build_dataset(cfg, True, LOG, kitti_frame_root)
    build_dataset(cfg, False, LOG, kitti_frame_root)        # evaluation sets are not checked (no labels needed)


def test_train_tool_stops_before_the_first_step(kitti_frame_root, tmp_path):
    """Also with --skip_eval, where the typo used to surface never."""
    out = tmp_path / 'out'
    with pytest.raises(ConfigError, match=r"no label of the train infos .* is named 'Cars'"):
        load_tool('train').main(['--cfg_file', CFG, '--data_path', kitti_frame_root, '--output_dir', str(out),
                                 '--workers', '0', '--no_progress', '--device', 'cpu', '--max_iters', '2',
                                 '--skip_eval', '--set', 'CLASS_NAMES', "['Cars', 'Pedestrian', 'Cyclist']",
                                 *NO_PLANES])
    assert not [f for _, _, files in os.walk(out) for f in files if f.endswith('.pth')]


def test_valid_types_without_labels_and_unknown_types_are_warnings_naming_the_files(kitti_frame_root, tmp_path,
                                                                                      caplog):
    root = tmp_path / 'kitti'
    shutil.copytree(kitti_frame_root, root)
    label = root / 'training' / 'label_2' / '000008.txt'
    lines = label.read_text().splitlines()
    label.write_text('\n'.join(['car' + lines[0][3:]] + lines[1:]) + '\n')       # one row typed in lower case
    assert load_tool('create_kitti_infos').main(['--data-path', str(root), '--workers', '1']) == 0
    cfg = load_config(CFG, NO_PLANES)                            # Car, Pedestrian, Cyclist
    with caplog.at_level(logging.WARNING, logger=LOG.name):
        build_dataset(cfg, True, LOG, str(root))
    msgs = [r.getMessage() for r in caplog.records]
    assert sum("CLASS_NAMES 'Pedestrian': no label of the train infos" in m for m in msgs) == 1
    assert sum("CLASS_NAMES 'Cyclist': no label" in m for m in msgs) == 1
    unknown = [m for m in msgs if "labels of type 'car'" in m]
    assert len(unknown) == 1 and f'(1 frames: {label})' in unknown[0] and "did you mean 'Car'?" in unknown[0]
    assert 'not trained on' in unknown[0] and 'case-sensitive' in unknown[0]
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger=LOG.name):        # training on 'car' itself: no type warning
        build_dataset(load_config(CFG, ['CLASS_NAMES', "['car', 'Car', 'Pedestrian']", *NO_PLANES]), True, LOG,
                      str(root))
    assert not [r for r in caplog.records if 'labels of type' in r.getMessage()]
