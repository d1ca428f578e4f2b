"""Export a trained detector as one deployable file: ``torch.export`` + AOTInductor (docs/deploy.md).

    python tools/export.py --cfg_file cfgs/kitti_models/ia_ssd_cpu.yaml --ckpt output/.../checkpoint_epoch_20.pth \\
        --out model.pt2

Then, with only torch and the custom ops (no model code):

    import torch, pdmssd.ops
    run = torch._inductor.aoti_load_package('model.pt2')
    boxes, scores, labels = run(points)     # points (N, 4) float32, contiguous, CPU: x, y, z, intensity

The package checks its input (dtype, shape, strides, device) on every call and raises RuntimeError naming what
differs; cast other clouds first (``points.float().contiguous()``, 4 columns).

The graph holds the inference model as ``Detector.predict`` runs it (BatchNorm folded, ``fuse_for_inference``),
batch 1, N dynamic, preceded by the point-cloud-range crop and followed by the descending-score order of
``predict``. The test-time ``sample_points`` step is *not* in the graph: it draws with numpy's per-frame generator
(``TEST_SEED`` + crc32 of the frame id), which no traced torch op reproduces; give the package the sampled points
(``sampled_points``), or export a config whose test-time NUM_POINTS is -1. ``--format ep`` writes a
``torch.export.save`` ExportedProgram instead (``torch.export.load(path).module()(points)``). ``--out`` is written
atomically (a temp file in its folder, renamed over it): a failed write leaves an existing file as it was.
"""
import argparse
import contextlib
import io
import os
import warnings

import numpy as np
import torch

from pdmssd.utils import cli
from pdmssd.utils.box_utils import mask_points_in_range

__all__ = ['ExportableDetector', 'export_program', 'sampled_points', 'save_package', 'main']


class ExportableDetector(torch.nn.Module):
    """``points (N, F) -> (boxes (M, 7), scores (M,), labels (M,) int64)`` for one frame, as ``Detector.predict``.

    Args:
        model: the eval-mode (fused) detector; point_cloud_range: (6,) of DATA_CONFIG; crop_z: None when the
            config has no ``mask_points_and_boxes_outside_range`` step, else that step's rule (x, y inside the
            range, inclusive) with z checked too (True, FILTER_Z) or not (False); score_thresh: ``Detector``'s
            extra threshold or None.
    """

    def __init__(self, model, point_cloud_range, crop_z=None, score_thresh=None):
        super().__init__()
        self.model = model
        self.register_buffer('pc_range', torch.as_tensor(np.asarray(point_cloud_range, np.float32)), persistent=False)
        self.crop_z = crop_z
        self.score_thresh = score_thresh

    def forward(self, points):
        points = points[torch.isfinite(points).all(dim=1)]          # predict drops such rows (with a warning)
        if self.crop_z is not None:                                 # the data processor's own rule
            points = points[mask_points_in_range(points, self.pc_range, use_z=self.crop_z)]
        # A frame with no point in range has no graph to run (predict returns 0 boxes): the package raises.
        torch._check(points.shape[0] >= 1, lambda: 'no point inside the point cloud range')
        pts = torch.cat([points.new_zeros(points.shape[0], 1), points], dim=1)
        pred_dicts, _ = self.model({'points': pts, 'batch_size': 1})
        pd = pred_dicts[0]
        boxes, scores, labels = pd['pred_boxes'].reshape(-1, 7), pd['pred_scores'].reshape(-1), \
            pd['pred_labels'].reshape(-1).long()
        if self.score_thresh is not None:
            keep = scores >= self.score_thresh
            boxes, scores, labels = boxes[keep], scores[keep], labels[keep]
        order = torch.sort(scores, descending=True, stable=True)[1]
        return boxes[order], scores[order], labels[order]


def _crop_rule(det):
    """None (no range step), False (x, y crop) or True (x, y, z crop) from the config's DATA_PROCESSOR."""
    proc = det.frames.template.data_processor
    if 'mask_points_and_boxes_outside_range' not in proc.names:
        return None
    return bool(proc.processors[proc.names.index('mask_points_and_boxes_outside_range')].cfg['FILTER_Z'])


def sampled_points(det, points, frame_id='000000'):
    """The (N, F) float32 points that ``det.predict(points, frame_id)`` gives its model (range crop and the
    seeded test-time sampling applied), i.e. the input that makes the package equal ``predict``."""
    data = det.frames.prepare(det.load_points(points), frame_id)
    if data is None:
        raise ValueError(f'frame {frame_id}: no point inside the point cloud range')
    return torch.from_numpy(np.ascontiguousarray(data['points'], dtype=np.float32))


def export_program(det, example_points, min_points=2):
    """``torch.export`` of ``ExportableDetector(det.inference_model)`` with a dynamic number of points N."""
    enc = det.frames.template.point_feature_encoder
    if list(enc.used_feature_list) != list(enc.src_feature_list):
        raise ValueError(f'export: the package takes the point columns the model reads; this config selects '
                         f'{list(enc.used_feature_list)} from {list(enc.src_feature_list)} (POINT_FEATURE_ENCODING), '
                         f'which the graph does not do: make both lists equal')
    module = ExportableDetector(det.inference_model, det.point_cloud_range, _crop_rule(det), det.score_thresh).eval()
    from pdmssd.models.model_utils.pointwise import onednn_fusion
    n = torch.export.Dim('num_points', min=min_points)
    # The oneDNN fused linear / conv + ReLU calls are eager-only kernels that an exported program cannot serialise
    # (the compiler fuses the plain ops itself): traced as addmm / conv + relu.
    with torch.no_grad(), onednn_fusion(False), warnings.catch_warnings():
        # the head keeps its last outputs as attributes (for its training loss); they are not part of the graph
        warnings.filterwarnings('ignore', message='The tensor attributes .* were assigned during export')
        return torch.export.export(module, (example_points,), dynamic_shapes=({0: n},), strict=False)


# AOTInductor compiles a check of every input's dtype, sizes, strides and device into the package, but runs it only
# where the environment variable AOTI_RUNTIME_CHECK_INPUTS is set; unchecked, 3 columns read past the tensor (a
# segfault) and float64 / int32 / (1, N, 4) / 5 columns are read as float32 (N, 4): nonsense boxes. The package is
# compiled with the check always on (its cost is a few comparisons per call).
_CHECK_GATE = "env_var_value != nullptr && env_var_value[0] != '0'"


@contextlib.contextmanager
def _input_checks_always_on():
    """While active, AOTInductor packages compile with their input checks switched on unconditionally; a torch
    whose generated code no longer has that switch is an error (a package is never written unchecked)."""
    from torch._inductor import codecache
    original = codecache.AotCodeCompiler.__dict__['compile']     # a classmethod

    def compile_with_checks(graph, wrapper_code, *args, **kwargs):
        if _CHECK_GATE not in wrapper_code:
            raise RuntimeError(f'export: the AOTInductor of torch {torch.__version__} has no input-check switch '
                               f'({_CHECK_GATE!r}) to turn on; tools/export.py must be adapted to it')
        return original.__func__(codecache.AotCodeCompiler, graph, wrapper_code.replace(_CHECK_GATE, 'true'),
                                 *args, **kwargs)
    codecache.AotCodeCompiler.compile = staticmethod(compile_with_checks)
    try:
        yield
    finally:
        codecache.AotCodeCompiler.compile = original


def check_out_path(out):
    """``--out`` must be a regular file or not exist yet (a device such as /dev/full, or a folder, would be
    replaced by the rename): ValueError otherwise."""
    if os.path.lexists(out) and not os.path.isfile(out):
        raise ValueError(f'export.py: --out {out} exists and is not a regular file; give the path of a .pt2 file')


def save_package(program, out, fmt='aoti'):
    """Write ``program`` to ``out``: an AOTInductor package (``aoti``, with its input checks on) or an
    ExportedProgram (``ep``). Built in memory, then written atomically: when the write fails (a full disk), an
    existing ``out`` is left as it was and an OSError names the file. Returns ``out``."""
    from pdmssd.train.checkpoint import atomic_write
    check_out_path(out)
    buf = io.BytesIO()
    if fmt == 'ep':
        torch.export.save(program, buf)
    else:
        with _input_checks_always_on():
            torch._inductor.aoti_compile_and_package(program, package_path=buf)
    existed = os.path.isfile(out)
    try:
        atomic_write(out, lambda f: f.write(buf.getbuffer()))
    except OSError as err:
        raise OSError(f'export.py: could not write {out} ({err.strerror or err}); '
                      + ('the file there is unchanged' if existed else 'nothing was written')) from None
    return out


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('--cfg_file', default=None, help="model config YAML (default: the checkpoint's own config)")
    p.add_argument('--ckpt', default=None, help='checkpoint of tools/train.py (none: random weights, for tests)')
    p.add_argument('--out', required=True, help='output file (.pt2)')
    p.add_argument('--format', choices=['aoti', 'ep'], default='aoti',
                   help='aoti: AOTInductor package (compiled; aoti_load_package); '
                        'ep: ExportedProgram (torch.export.save; torch.export.load)')
    p.add_argument('--example', default=None,
                   help='point file traced as the example input (default: tests/data/kitti/.../000008.bin)')
    p.add_argument('--seed', type=int, default=0, help='torch seed of the random weights when no --ckpt is given')
    p.add_argument('--allow_unsafe_checkpoint', action='store_true', default=None,
                   help='read a trusted checkpoint that needs a full unpickle (see tools/test.py)')
    p.add_argument('--set', dest='set_cfgs', default=None, nargs=argparse.REMAINDER, help='config overrides')
    cli.add_ckpt_imports_flag(p)
    cli.add_debug_flag(p)
    return p.parse_args(argv)


def main(argv=None):
    args = parse_args(argv)
    from pdmssd.api import Detector
    if args.cfg_file is None and args.ckpt is None:
        raise ValueError('export.py: give --cfg_file, --ckpt, or both')
    check_out_path(args.out)                        # before minutes of compiling
    torch.manual_seed(args.seed)
    with warnings.catch_warnings():
        if args.ckpt is None:
            warnings.simplefilter('ignore', UserWarning)    # random weights are what was asked for
        det = Detector(args.cfg_file, ckpt=args.ckpt, device='cpu', set_list=args.set_cfgs,
                       allow_unsafe_checkpoint=args.allow_unsafe_checkpoint, allow_imports=args.allow_ckpt_imports)
    repo = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    example = args.example or os.path.join(repo, 'tests', 'data', 'kitti', 'training', 'velodyne', '000008.bin')
    program = export_program(det, sampled_points(det, example))
    path = save_package(program, args.out, args.format)
    print(f'export.py: wrote {path} ({args.format})')
    return 0


if __name__ == '__main__':
    cli.run_main(main)
