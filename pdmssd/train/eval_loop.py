"""Evaluation loop (KITTI metric through ``dataset.evaluation``) and the inference-time measurement.

``eval_one_epoch`` runs the detector under ``torch.inference_mode`` (``no_grad`` when called from training,
so no inference tensors can leak into a module cache used by the next training step), turns predictions
into KITTI annos with ``dataset.generate_prediction_dicts`` (writing KITTI txt files when ``save_to_file``),
gathers them from every rank, writes ``result.pkl`` and returns the metric.

``measure_inference_time`` reports batch-1 latency (model only, and data loading separately) and throughput at
a batch size k as separate numbers (warm-up first, ``torch.cuda.synchronize`` around timed regions, medians).
"""
import inspect
import os
import pickle
import statistics
import time

import numpy as np
import torch

from pdmssd.train import dist as dist_utils
from pdmssd.train.checkpoint import unwrap_model
from pdmssd.utils.common_utils import cpu_model_name, numpy_blas_limit


def _sync(device):
    if device is not None and device.type == 'cuda':
        torch.cuda.synchronize(device)


def _gather_ordered(items, num_samples):
    """Rank shards (sampler order ``order[r::world]``) -> one list in sampler order, padding removed."""
    if not dist_utils.is_dist():
        return items[:num_samples]
    world = torch.distributed.get_world_size()
    parts = [None] * world
    torch.distributed.all_gather_object(parts, items)
    merged = []
    for i in range(max(len(p) for p in parts)):
        for r in range(world):
            if i < len(parts[r]):
                merged.append(parts[r][i])
    return merged[:num_samples]


def _call_evaluation(dataset, det_annos, class_names, **kwargs):
    """``dataset.evaluation`` with the optional keyword arguments its signature accepts."""
    params = inspect.signature(dataset.evaluation).parameters
    accepts_all = any(p.kind == p.VAR_KEYWORD for p in params.values())
    kw = {k: v for k, v in kwargs.items() if v is not None and (accepts_all or k in params)}
    return dataset.evaluation(det_annos, class_names, **kw)


def eval_one_epoch(model, loader, dataset, class_names, to_device, device, output_dir=None, save_to_file=False,
                   logger=None, inference_mode=True, eval_metric=None, progress=False):
    """Evaluate ``model`` on ``loader``; returns (result_str, result_dict, det_annos).

    ``output_dir`` receives ``result.pkl`` and, with ``save_to_file``, ``final_result/data/<frame>.txt``.
    """
    model = unwrap_model(model)   # every rank holds the same weights: no DDP collectives during evaluation
    was_training = model.training
    model.eval()
    rank, _ = dist_utils.get_dist_info()
    txt_dir = None
    if save_to_file and output_dir is not None:
        txt_dir = os.path.join(output_dir, 'final_result', 'data')
        os.makedirs(txt_dir, exist_ok=True)
    det_annos, recall = [], {}
    ctx = torch.inference_mode if inference_mode else torch.no_grad
    it = loader
    if progress and rank == 0:
        from tqdm import tqdm
        it = tqdm(loader, desc='eval', leave=False, dynamic_ncols=True)
    t0 = time.time()
    with ctx():
        for batch in it:
            to_device(batch, device)
            pred_dicts, recall_dict = model(batch)
            for k, v in (recall_dict or {}).items():
                fv = float(v) if np.isscalar(v) or (torch.is_tensor(v) and v.numel() == 1) else None
                if fv is not None:
                    recall[k] = recall.get(k, 0.0) + fv
            with numpy_blas_limit(1):   # the box conversions' numpy matmuls: see numpy_blas_limit
                annos = dataset.generate_prediction_dicts(batch, pred_dicts, class_names, output_path=txt_dir)
            det_annos.extend(annos)
    elapsed = time.time() - t0
    if was_training:
        model.train()
    det_annos = _gather_ordered(det_annos, len(dataset))
    recall = dist_utils.all_reduce_mean(recall) if recall else recall
    if rank != 0:
        return '', {}, det_annos
    result_dict = {}
    if 'gt' in recall and recall['gt'] > 0:
        for k, v in recall.items():
            if k != 'gt':
                result_dict[f'recall/{k}'] = v / recall['gt']
    if output_dir is not None:
        os.makedirs(output_dir, exist_ok=True)
        with open(os.path.join(output_dir, 'result.pkl'), 'wb') as f:
            pickle.dump(det_annos, f)
    num_boxes = sum(len(a.get('name', [])) for a in det_annos)
    if logger is not None:
        logger.info(f'evaluated {len(det_annos)} frames in {elapsed:.1f}s ({elapsed / max(1, len(det_annos)):.3f} '
                    f's/frame incl. data), {num_boxes} boxes ({num_boxes / max(1, len(det_annos)):.2f}/frame)')
    result_str, metric = _call_evaluation(dataset, det_annos, class_names, eval_metric=eval_metric,
                                          output_path=output_dir)
    result_dict.update(metric or {})
    if logger is not None:
        logger.info('\n' + str(result_str))
        if output_dir is not None:
            logger.info(f'results saved to {output_dir}')
    return result_str, result_dict, det_annos


def hardware_description(device):
    if device is not None and device.type == 'cuda':
        hw = torch.cuda.get_device_name(device)
    else:
        hw = f'{cpu_model_name()} ({torch.get_num_threads()} torch threads)'
    return f'{hw}; torch {torch.__version__}'


def _time_batches(model, loader, to_device, device, warmup, max_batches):
    """Per batch: (data seconds, model seconds incl. host->device copy) after ``warmup`` batches."""
    data_t, model_t = [], []
    it = iter(loader)
    n = 0
    while n < warmup + max_batches:
        t0 = time.perf_counter()
        try:
            batch = next(it)
        except StopIteration:
            if n == 0:
                raise ValueError('no data to time') from None
            it = iter(loader)   # small sets: cycle, so warm-up + timed batches always run
            continue
        t1 = time.perf_counter()
        _sync(device)
        t2 = time.perf_counter()
        to_device(batch, device)
        model(batch)
        _sync(device)
        t3 = time.perf_counter()
        if n >= warmup:
            data_t.append(t1 - t0)
            model_t.append(t3 - t2)
        n += 1
    return data_t, model_t


def measure_inference_time(model, make_loader, to_device, device, batch_size=1, warmup=5, frames=50,
                           logger=None):
    """Latency at batch 1 and throughput at ``batch_size`` (if > 1), both as medians over timed batches.

    ``make_loader(bs)`` returns an evaluation loader with that batch size. Returns a dict of numbers.
    """
    model = unwrap_model(model)
    model.eval()
    out = {'hardware': hardware_description(device)}
    with torch.inference_mode():
        data_t, model_t = _time_batches(model, make_loader(1), to_device, device, warmup, frames)
        out['latency_bs1_ms_median'] = 1e3 * statistics.median(model_t)
        out['latency_bs1_ms_p90'] = 1e3 * float(np.percentile(model_t, 90))
        out['data_bs1_ms_median'] = 1e3 * statistics.median(data_t)
        out['timed_frames_bs1'] = len(model_t)
        if batch_size > 1:
            n_batches = max(1, frames // batch_size)
            data_k, model_k = _time_batches(model, make_loader(batch_size), to_device, device,
                                            max(1, warmup // batch_size), n_batches)
            out['throughput_bs'] = batch_size
            out['throughput_fps_model'] = batch_size / statistics.median(model_k)
            out['throughput_fps_with_data'] = batch_size / statistics.median(
                [a + b for a, b in zip(data_k, model_k)])
    if logger is not None:
        lines = [f'inference time on {out["hardware"]} (model = host->device copy + forward incl. '
                 f'post-processing; data = loading + augmentation-free preprocessing + collate):',
                 f'  batch 1 latency: median {out["latency_bs1_ms_median"]:.1f} ms, '
                 f'p90 {out["latency_bs1_ms_p90"]:.1f} ms over {out["timed_frames_bs1"]} frames after {warmup} '
                 f'warm-up; data {out["data_bs1_ms_median"]:.1f} ms']
        if batch_size > 1:
            lines.append(f'  throughput at batch {batch_size}: {out["throughput_fps_model"]:.1f} frames/s (model), '
                         f'{out["throughput_fps_with_data"]:.1f} frames/s (with data loading in the main process)')
        logger.info('\n'.join(lines))
    return out
