"""Rename the state-dict keys of an older pdmssd checkpoint to the current (OpenPCDet) names.

    python tools/convert_checkpoint.py OLD.pth NEW.pth [--cfg_file cfgs/kitti_models/ia_ssd.yaml] [--report r.json]

Every other entry of the file (optimizer state, epoch, config, ...) is kept. The report lists every key mapped
(old -> new) and, with ``--cfg_file``, every key the model expects but the file lacks (missing), every key the file has
but the model does not (unexpected) and every shape mismatch. Exit status 1 when any of those three is non-empty.
"""
import argparse
import json
import os
import sys
import warnings

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if REPO not in sys.path:
    sys.path.insert(0, REPO)

from pdmssd.utils import cli  # noqa: E402


def model_state_for(cfg_file):
    """The state dict of a freshly built model of ``cfg_file`` (names and shapes to check against)."""
    from pdmssd.api import Detector
    with warnings.catch_warnings():
        warnings.simplefilter('ignore')
        return Detector(cfg_file, device='cpu').model.state_dict()


def convert(src, dst, cfg_file=None, allow_unsafe=None):
    """Convert ``src`` to ``dst``; returns the report dict."""
    from pdmssd.train import checkpoint as C
    from pdmssd.train import checkpoint_compat as X
    same = os.path.exists(src) and os.path.exists(dst) and os.path.samefile(src, dst)   # also a hard link
    if same or os.path.realpath(src) == os.path.realpath(dst):
        raise ValueError(f'{dst} is the input file {src}: write the converted checkpoint to another file '
                         f'(the input stays as it is)')
    ckpt = C.load_checkpoint_file(src, allow_unsafe=allow_unsafe)
    state = C.model_state_of(ckpt)
    if not isinstance(state, dict):
        raise ValueError(f'{src}: no model_state dict in this file')
    renamed, mapped = X.rename_legacy_keys(state)
    report = {'source': os.path.abspath(src), 'written': os.path.abspath(dst),
              'origin': X.describe_checkpoint(ckpt), 'mapped': mapped}
    if cfg_file is not None:
        report.update(X.compare_state(renamed, model_state_for(cfg_file)))
    out = dict(ckpt, model_state=renamed) if isinstance(ckpt, dict) and 'model_state' in ckpt else renamed
    C.atomic_torch_save(out, dst)
    return report


def print_report(report, stream=sys.stdout):
    print(f"{report['source']} ({report['origin']}) -> {report['written']}", file=stream)
    print(f"mapped: {len(report['mapped'])}", file=stream)
    for old, new in report['mapped']:
        print(f'  {old} -> {new}', file=stream)
    for what in ('missing', 'unexpected', 'mismatched'):
        if what in report:
            print(f'{what}: {len(report[what])}', file=stream)
            for item in report[what]:
                print(f'  {item}', file=stream)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument('src', help='checkpoint to convert')
    p.add_argument('dst', help='where to write the converted checkpoint')
    p.add_argument('--cfg_file', default=None, help='model config to check the converted keys and shapes against')
    p.add_argument('--report', default=None, help='also write the report as JSON here')
    p.add_argument('--allow_unsafe_checkpoint', action='store_true', default=None,
                   help='load checkpoints that only a full unpickle can read: this runs code the file may hold, '
                        'so only for files you trust (same as PDMSSD_ALLOW_UNSAFE_CKPT=1; default: refuse)')
    cli.add_debug_flag(p)
    args = p.parse_args(argv)
    report = convert(args.src, args.dst, args.cfg_file, allow_unsafe=args.allow_unsafe_checkpoint)
    print_report(report)
    if args.report:
        with open(args.report, 'w') as f:
            json.dump(report, f, indent=1)
    bad = any(report.get(k) for k in ('missing', 'unexpected', 'mismatched'))
    return 1 if bad else 0


if __name__ == '__main__':
    cli.run_main(main)
