"""A small synthetic KITTI-format dataset made once per size and seed (the memorisation check, the data and model
benchmarks): frames of the project's generator with their infos and GT database."""
import json
import os

from tool_modules import load_tool


def make_frames(data_dir, frames, seed):
    """``frames`` synthetic training frames (+1 unused val frame) with infos in ``data_dir``; reused when a stamp
    says they were made with the same size and seed by the current generator version, regenerated otherwise."""
    stamp = os.path.join(data_dir, 'overfit_stamp.json')
    want = {'frames': frames, 'seed': seed}
    from pdmssd.datasets.synthetic.generate import generate_dataset, stale_reason
    if os.path.isfile(stamp) and json.load(open(stamp)) == want:
        why = stale_reason(data_dir)
        if why is None:
            return
        print(f'{why}: regenerating it', flush=True)
    generate_dataset(data_dir, frames, 1, seed=seed, workers=1)
    load_tool('create_kitti_infos').main(['--data-path', data_dir, '--workers', '1'])
    json.dump(want, open(stamp, 'w'))
