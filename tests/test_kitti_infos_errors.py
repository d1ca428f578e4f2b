"""create_kitti_infos tries every frame and reports all bad ones at once (like tools/validate_dataset.py)."""
import os
import shutil

import pytest

from conftest import TEST_DATA, load_tool
from pdmssd.datasets.kitti.kitti_infos import FrameErrors, create_kitti_infos


def _four_frames(root):
    """A KITTI root whose train split is frame 000008 copied as 000001..000004."""
    src = os.path.join(TEST_DATA, 'kitti', 'training')
    for sub, ext in (('calib', '.txt'), ('image_2', '.png'), ('label_2', '.txt'), ('velodyne', '.bin')):
        os.makedirs(root / 'training' / sub)
        for i in range(1, 5):
            shutil.copy(os.path.join(src, sub, '000008' + ext), root / 'training' / sub / f'00000{i}{ext}')
    os.makedirs(root / 'ImageSets')
    (root / 'ImageSets' / 'train.txt').write_text('000001\n000002\n000003\n000004\n')


def test_every_bad_frame_is_reported(tmp_path, capsys):
    root = tmp_path / 'kitti'
    _four_frames(root)
    (root / 'training' / 'label_2' / '000002.txt').write_text('Car 0 0 0 1 2 3\n')
    (root / 'training' / 'velodyne' / '000004.bin').write_bytes(b'\0' * 10)
    with pytest.raises(FrameErrors) as err:
        create_kitti_infos(str(root), workers=2, splits=('train',))
    assert [e.split(':')[0] for e in err.value.errors] == ['000002', '000004']
    msg = str(err.value)
    assert msg.startswith('2 of 4 frames') and '000002.txt:1' in msg and '000004.bin' in msg
    assert not (root / 'kitti_infos_train.pkl').exists()           # nothing half-written
    assert load_tool('create_kitti_infos').main(['--data-path', str(root), '--workers', '1']) == 1
    printed = capsys.readouterr().err
    assert '2 of 4 frames' in printed and '000002' in printed and '000004' in printed
