"""What tools/train.py and tools/test.py share: the run folder, the device / process group, and the dataset and
model of a config (the data loader is :func:`pdmssd.datasets.dataloader.build_loader`). Imports are lazy so that the
tools' ``--help`` stays fast."""
import os

__all__ = ['run_dir', 'init_device', 'build_dataset', 'build_model', 'get_to_device']


def run_dir(args, cfg_file=None):
    """``<output_dir>/<cfg name>/<extra_tag>`` of the tool arguments (OpenPCDet's layout)."""
    name = os.path.splitext(os.path.basename(cfg_file or args.cfg_file))[0]
    return os.path.join(os.path.abspath(args.output_dir), name, args.extra_tag)


def init_device(args):
    """(rank, world size, device): torchrun's process group with --launcher pytorch, else one process."""
    import torch
    from pdmssd.train import dist as dist_utils
    if args.launcher == 'pytorch':
        rank, world, _, device = dist_utils.init_dist_pytorch(args.dist_backend, args.dist_timeout)
        return rank, world, device
    return 0, 1, torch.device(args.device or ('cuda' if torch.cuda.is_available() else 'cpu'))


def build_dataset(cfg, training, logger, root_path=None):
    """The dataset of ``cfg.DATA_CONFIG`` (logged with its frame count)."""
    from pdmssd.datasets import build_dataset as build
    dataset = build(cfg.DATA_CONFIG, cfg.CLASS_NAMES, training=training, root_path=root_path, logger=logger)
    logger.info(f'{"training" if training else "evaluation"} set: {type(dataset).__name__}, {len(dataset)} frames')
    return dataset


def build_model(cfg, dataset):
    from pdmssd.models import build_detector
    return build_detector(cfg.MODEL, num_class=len(cfg.CLASS_NAMES), dataset=dataset)


def get_to_device():
    from pdmssd.models import load_data_to_device
    return load_data_to_device
