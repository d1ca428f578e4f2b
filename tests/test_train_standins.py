"""Small stand-in detector and dataset for the training-machinery tests (plus checks of the stand-ins).

They follow the team interfaces (batch_dict keys, ``model(batch)`` returns ``(ret, tb, disp)`` in training and
``(pred_dicts, recall_dict)`` in eval, ``dataset.collate_batch / generate_prediction_dicts / evaluation``) and use
every kind of RNG a real pipeline uses: numpy's global RNG, Python's ``random``, torch's CPU RNG and a
per-dataset ``np.random.Generator`` in augmentation, and torch's RNG (dropout, random subsampling) in the model.
"""
import os
import random

import numpy as np
import torch
from torch import nn

from pdmssd.config import Key
from pdmssd.registry import DATASETS, DETECTORS

TOY_CLASSES = ['Car', 'Pedestrian']


@DATASETS.register('ToyTrainDataset')
class ToyTrainDataset(torch.utils.data.Dataset):
    CONFIG_KEYS = {
        'NUM_FRAMES': Key(10, 'frames in the set'),
        'NUM_POINTS': Key(48, 'points per frame'),
        'AUGMENT': Key(True, 'random augmentation in training'),
        'NAN_FRAMES': Key([], 'indices of frames whose points are NaN (NaN-guard tests)'),
        'POINT_CLOUD_RANGE': Key([0.0, -10.0, -3.0, 20.0, 10.0, 1.0], 'range'),
    }

    def __init__(self, dataset_cfg, class_names, training=True, root_path=None, logger=None, seed=None):
        self.cfg, self.class_names, self.training = dataset_cfg, list(class_names), training
        self.point_cloud_range = np.array(dataset_cfg.POINT_CLOUD_RANGE, dtype=np.float32)
        self.num_point_features = 4
        self.rng = np.random.default_rng(0)   # replaced per frame by the seeded loader
        self.epoch = 0

    def set_epoch(self, epoch):
        self.epoch = epoch

    def __len__(self):
        return int(self.cfg.NUM_FRAMES)

    def __getitem__(self, i):
        base = np.random.default_rng(1000 + i)
        pts = base.uniform([0, -8, -2, 0], [18, 8, 0.5, 1], size=(self.cfg.NUM_POINTS, 4)).astype(np.float32)
        box = np.array([base.uniform(5, 15), base.uniform(-5, 5), -1.0, 4.0, 1.8, 1.5, base.uniform(-3, 3),
                        1 + i % 2], dtype=np.float32)
        if self.training and self.cfg.AUGMENT:
            ang = np.random.uniform(-0.5, 0.5)                       # numpy global RNG
            c, s = np.cos(ang), np.sin(ang)
            rot = np.array([[c, -s], [s, c]], dtype=np.float32)
            pts[:, :2] = pts[:, :2] @ rot.T
            box[:2] = rot @ box[:2]
            box[6] += ang
            if random.random() < 0.5:                                 # python RNG
                pts[:, 1] *= -1
                box[1] *= -1
                box[6] *= -1
            scale = self.rng.uniform(0.95, 1.05)                      # dataset Generator
            pts[:, :3] *= scale
            box[:6] *= scale
            pts[:, 3] += torch.rand(len(pts)).numpy() * 0.01          # torch CPU RNG
        if i in list(self.cfg.NAN_FRAMES):
            pts[:, :3] = np.nan
        return {'points': pts, 'gt_boxes': box[None], 'frame_id': f'{i:06d}'}

    def collate_batch(self, items):
        pts = [np.concatenate([np.full((len(d['points']), 1), b, np.float32), d['points']], 1)
               for b, d in enumerate(items)]
        m = max(len(d['gt_boxes']) for d in items)
        gt = np.zeros((len(items), m, 8), np.float32)
        for b, d in enumerate(items):
            gt[b, :len(d['gt_boxes'])] = d['gt_boxes']
        return {'points': np.concatenate(pts, 0), 'gt_boxes': gt, 'batch_size': len(items),
                'frame_id': np.array([d['frame_id'] for d in items])}

    def generate_prediction_dicts(self, batch_dict, pred_dicts, class_names, output_path=None):
        annos = []
        for b, pred in enumerate(pred_dicts):
            labels = pred['pred_labels'].cpu().numpy()
            anno = {'name': np.array(class_names)[labels - 1], 'score': pred['pred_scores'].cpu().numpy(),
                    'boxes_lidar': pred['pred_boxes'].cpu().numpy(), 'frame_id': batch_dict['frame_id'][b]}
            annos.append(anno)
            if output_path is not None:
                with open(os.path.join(output_path, f'{anno["frame_id"]}.txt'), 'w') as f:
                    for n, sc, bx in zip(anno['name'], anno['score'], anno['boxes_lidar']):
                        f.write(f'{n} ' + ' '.join(f'{v:.4f}' for v in bx) + f' {sc:.4f}\n')
        return annos

    def evaluation(self, det_annos, class_names, **kwargs):
        frames = [a['frame_id'] for a in det_annos]
        mean_score = float(np.mean([a['score'].mean() for a in det_annos]))
        return f'toy metric over {len(frames)} frames: {mean_score:.4f}', {'toy/mean_score': mean_score,
                                                                            'toy/frames': len(frames)}


@DETECTORS.register('ToyDetector')
class ToyDetector(nn.Module):
    CONFIG_KEYS = {'WIDTH': Key(16, 'hidden width'), 'DROPOUT': Key(0.2, 'dropout p'),
                   'SUBSAMPLE': Key(32, 'random points kept per frame in training')}

    def __init__(self, model_cfg, num_class, dataset=None):
        super().__init__()
        self.model_cfg, self.num_class = model_cfg, num_class
        w = model_cfg.WIDTH
        self.enc = nn.Sequential(nn.Linear(4, w), nn.BatchNorm1d(w), nn.ReLU(), nn.Dropout(model_cfg.DROPOUT),
                                 nn.Linear(w, w))
        self.box = nn.Linear(w, 7)
        self.cls = nn.Linear(w, num_class)
        self.register_buffer('global_step', torch.LongTensor(1).zero_())

    def update_global_step(self):
        self.global_step += 1

    def forward(self, batch_dict):
        pts, bs = batch_dict['points'], batch_dict['batch_size']
        feats = []
        for b in range(bs):
            p = pts[pts[:, 0] == b, 1:]
            if self.training:
                p = p[torch.randperm(len(p))[:self.model_cfg.SUBSAMPLE]]   # model-side torch RNG
            feats.append(p)
        f = self.enc(torch.cat(feats, 0))
        sizes = [len(p) for p in feats]
        pooled = torch.stack([x.max(0).values for x in f.split(sizes)])
        box, logit = self.box(pooled), self.cls(pooled)
        if self.training:
            gt = batch_dict['gt_boxes'][:, 0]
            loss_box = nn.functional.smooth_l1_loss(box, gt[:, :7])
            loss_cls = nn.functional.cross_entropy(logit, gt[:, 7].long() - 1)
            loss = loss_box + loss_cls
            tb = {'loss_box': loss_box.item(), 'loss_cls': loss_cls.item(), 'num_pos': float(bs)}
            return {'loss': loss}, tb, {}
        score, label = torch.sigmoid(logit).max(1)
        preds = [{'pred_boxes': box[b:b + 1], 'pred_scores': score[b:b + 1], 'pred_labels': label[b:b + 1] + 1}
                 for b in range(bs)]
        return preds, {'gt': float(bs), 'roi_0.3': float(bs) / 2}


def toy_to_device(batch, device):
    for k in ('points', 'gt_boxes'):
        if isinstance(batch.get(k), np.ndarray):
            batch[k] = torch.from_numpy(batch[k]).float().to(device)


def toy_cfg_dict(**data_over):
    data = {'DATASET': 'ToyTrainDataset', 'NUM_FRAMES': 10, 'NUM_POINTS': 48}
    data.update(data_over)
    return {'CLASS_NAMES': TOY_CLASSES, 'DATA_CONFIG': data,
            'MODEL': {'NAME': 'ToyDetector', 'WIDTH': 16},
            'OPTIMIZATION': {'BATCH_SIZE_PER_GPU': 4, 'NUM_EPOCHS': 3, 'OPTIMIZER': 'adam_onecycle', 'LR': 0.01}}


def toy_cfg(**data_over):
    """Resolved toy config without importing the real model/dataset packages (unit tests of the machinery)."""
    from easydict import EasyDict
    from pdmssd.config import resolve_keys, resolve_module
    from pdmssd.train.optimization import OPTIMIZATION_KEYS
    d = toy_cfg_dict(**data_over)
    return EasyDict({'CLASS_NAMES': d['CLASS_NAMES'],
                     'DATA_CONFIG': resolve_module(d['DATA_CONFIG'], 'DATASETS', 'cfg.DATA_CONFIG'),
                     'MODEL': resolve_module(d['MODEL'], 'DETECTORS', 'cfg.MODEL'),
                     'OPTIMIZATION': resolve_keys(d['OPTIMIZATION'], OPTIMIZATION_KEYS, 'cfg.OPTIMIZATION')})


# ----------------------------------------------------------------------------------------- stand-in checks
def test_standin_dataset_augments_from_every_rng_kind():
    cfg = toy_cfg()
    ds = ToyTrainDataset(cfg.DATA_CONFIG, TOY_CLASSES, training=True)
    a = ds[3]['points']
    b = ds[3]['points']
    assert not np.array_equal(a, b)        # augmentation is random ...
    ev = ToyTrainDataset(cfg.DATA_CONFIG, TOY_CLASSES, training=False)
    assert np.array_equal(ev[3]['points'], ev[3]['points'])   # ... evaluation is not


def test_standin_detector_train_and_eval_outputs():
    cfg = toy_cfg()
    ds = ToyTrainDataset(cfg.DATA_CONFIG, TOY_CLASSES, training=True)
    model = ToyDetector(cfg.MODEL, 2)
    batch = ds.collate_batch([ds[0], ds[1]])
    toy_to_device(batch, 'cpu')
    ret, tb, _ = model(batch)
    assert ret['loss'].requires_grad and set(tb) == {'loss_box', 'loss_cls', 'num_pos'}
    model.eval()
    preds, recall = model(batch)
    assert len(preds) == 2 and preds[0]['pred_boxes'].shape == (1, 7) and recall['gt'] == 2
