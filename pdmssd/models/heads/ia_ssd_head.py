"""IA-SSD detection head: cls / box FC branches on the centre features, targets and every loss of IA-SSD (Zhang et al., CVPR 2022).

Subclassing (PDM-SSD's hybrid head): override :meth:`IASSD_Head.get_center_features` to build the FC input
(e.g. concatenate BEV features, apply attention; pass the widened ``input_channels`` to ``__init__``), extend
``CONFIG_KEYS`` with ``{**IASSD_Head.CONFIG_KEYS, ...}``, and override :meth:`get_loss` calling ``super().get_loss()``
to add terms. Targets are computed on ``batch_dict['centers_xyz']`` (all centres, votes + pseudo centres alike);
the vote loss uses only ``vote_seeds`` / ``vote_offsets``.
"""
import logging

import torch
import torch.nn as nn
import torch.nn.functional as F

from pdmssd.config import Key, resolve_keys
from pdmssd.models.model_utils import losses as L
from pdmssd.models.model_utils.box_coder import BOX_CODERS, MEAN_SIZE_KITTI
from pdmssd.models.model_utils.host import host_item, may_be_true, values_known
from pdmssd.models.model_utils.pointwise import mlp_rows
from pdmssd.models.model_utils.target_assigner import assign_points_to_boxes
from pdmssd.registry import HEADS

logger = logging.getLogger('pdmssd')

BOX_CODER_CONFIG_KEYS = {
    'ANGLE_BIN_NUM': Key(12, 'number of heading bins (code size 6 + 2 * bins)'),
    'USE_MEAN_SIZE': Key(True, 'normalise centre/size residuals by the class mean size'),
    'MEAN_SIZE': Key(MEAN_SIZE_KITTI, 'per class (in CLASS_NAMES order) mean (dx, dy, dz) in metres'),
}

TARGET_CONFIG_KEYS = {
    'GT_EXTRA_WIDTH': Key([0.2, 0.2, 0.2], 'centres inside only GT boxes enlarged by this (total size) are ignored '
                          '(label -1) in the centre classification loss'),
    'SA_EXTRA_WIDTH': Key([0.5, 0.5, 0.5], 'SA-layer points inside GT boxes enlarged by this are positives of the '
                          'instance (sampling) loss (the original box has priority)'),
    'VOTE_EXTRA_WIDTH': Key([1.0, 1.0, 1.0], "seeds inside GT boxes enlarged by this get a vote target ('extend_gt')"),
    'BOX_CODER': Key('PointResidual_BinOri_Coder', 'box coder', choices=sorted(BOX_CODERS)),
    'BOX_CODER_CONFIG': Key(schema=BOX_CODER_CONFIG_KEYS, doc='box coder options'),
}

LOSS_WEIGHTS_KEYS = {
    'vote_weight': Key(1.0, 'weight of the vote (centre offset) loss'),
    'ins_aware_weight': Key([0.0, 1.0, 1.0], 'per SA layer k: weight of its instance (sampling) loss; layers without '
                            'a confidence branch are skipped; missing entries count as 0'),
    'point_cls_weight': Key(1.0, 'weight of the centre classification loss'),
    'point_box_weight': Key(1.0, 'weight of the box loss'),
    'corner_weight': Key(1.0, 'weight of the corner loss'),
    'dir_weight': Key(0.2, 'weight of the heading-bin cross-entropy inside the box loss'),
    'code_weights': Key([1.0] * 6, 'weights of the 6 centre/size residuals'),
}

LOSS_CONFIG_KEYS = {
    'LOSS_WEIGHTS': Key(schema=LOSS_WEIGHTS_KEYS, doc='loss weights (lower-case names as in OpenPCDet)'),
    'CENTERNESS_REGULARIZATION': Key(True, 'centre classification targets are one-hot x centerness'),
    'CENTERNESS_REGULARIZATION_SA': Key(True, 'SA instance targets are one-hot x centerness (the reference switches '
                                        'this by the next layer\'s sampler name; same result for IA-SSD)'),
    'CORNER_LOSS_REGULARIZATION': Key(True, 'add the corner loss'),
    'BOX_REG_BETA': Key(1.0 / 9.0, 'smooth-L1 beta of the centre/size residual loss'),
    'REFERENCE_RES_LOSS': Key(True, 'True (reference, the published recipe) = heading-residual loss as a mean over '
                              'ALL centres times sum(w+): non-positives are pulled to residual 0 of bin 0 and '
                              'positives are diluted by 1/(B*Nc). False = sum over positives / max(P, 1) of the '
                              'residual of the GT bin (docs/pdm_ssd.md, "Loss switches")'),
    'CORNER_LOSS_ANCHOR': Key('predicted', "mean size used to decode boxes for the corner loss: 'predicted' = the "
                              "predicted class (reference, the published recipe), 'gt' = the GT class (as the "
                              "regression targets)", choices=['gt', 'predicted']),
}


def fc_branch(in_channels, widths, out_channels):
    """Linear (no bias) -> BN1d -> ReLU per width, then Linear(out_channels, bias=True)."""
    layers, c = [], in_channels
    for w in widths:
        layers += [nn.Linear(c, w, bias=False), nn.BatchNorm1d(w), nn.ReLU()]
        c = w
    layers.append(nn.Linear(c, out_channels, bias=True))
    return nn.Sequential(*layers)


@HEADS.register('IASSD_Head')
class IASSD_Head(nn.Module):
    """Point head on the aggregated centres.

    Args:
        model_cfg: MODEL.POINT_HEAD config (``CONFIG_KEYS``).
        input_channels: channels of the FC input (``get_center_features`` output), 512 for IA-SSD.
        num_class: number of foreground classes.
        predict_boxes_when_training: also decode boxes in training (``batch_box_preds``).
    Reads from batch_dict: ``centers_features`` (B*Nc, C), ``centers_xyz`` (B, Nc, 3), ``frame_valid`` (B,), in training
    also ``gt_boxes`` (B, M, 8), ``vote_seeds``/``vote_offsets`` (B, Nv, 3), ``encoder_xyz``, ``sa_ins_preds``.
    Writes: ``batch_cls_preds`` (B*Nc, num_class) logits, ``batch_box_preds`` (B*Nc, 7), ``batch_index`` (B*Nc,),
    ``cls_preds_normalized`` False.
    """
    CONFIG_KEYS = {
        'CLS_FC': Key([256, 256], 'hidden widths of the classification branch'),
        'REG_FC': Key([256, 256], 'hidden widths of the box branch'),
        'TARGET_CONFIG': Key(schema=TARGET_CONFIG_KEYS, doc='target assignment'),
        'LOSS_CONFIG': Key(schema=LOSS_CONFIG_KEYS, doc='losses'),
        'WARN_NO_POSITIVE_ITERS': Key(200, 'log a warning when a class has GT boxes in the batch but no positive '
                                      'centre for this many consecutive training iterations (0 = never); usually '
                                      'a target-width / point-density problem on custom data'),
    }

    def __init__(self, model_cfg, input_channels, num_class, predict_boxes_when_training=False, **kwargs):
        super().__init__()
        self.model_cfg = resolve_keys(model_cfg, self.CONFIG_KEYS, where='MODEL.POINT_HEAD')
        self.num_class = num_class
        self.predict_boxes_when_training = predict_boxes_when_training
        tc = self.model_cfg.TARGET_CONFIG
        bc = tc.BOX_CODER_CONFIG
        if bc.USE_MEAN_SIZE and len(bc.MEAN_SIZE) != num_class:
            raise ValueError(f'MODEL.POINT_HEAD.TARGET_CONFIG.BOX_CODER_CONFIG.MEAN_SIZE has {len(bc.MEAN_SIZE)} '
                             f'entries but there are {num_class} classes (one mean size per class is needed)')
        self.box_coder = BOX_CODERS[tc.BOX_CODER](bc.ANGLE_BIN_NUM, bc.USE_MEAN_SIZE, bc.MEAN_SIZE)
        self.cls_center_layers = fc_branch(input_channels, self.model_cfg.CLS_FC, num_class)
        self.box_center_layers = fc_branch(input_channels, self.model_cfg.REG_FC, self.box_coder.code_size)
        self.forward_ret_dict = None
        self._no_pos_iters = [0] * num_class

    # ------------------------------------------------------------------------------------------- forward
    def get_center_features(self, batch_dict):
        """FC input (B*Nc, input_channels). Subclasses override this to add feature channels."""
        return batch_dict['centers_features']

    def forward(self, batch_dict):
        feats = self.get_center_features(batch_dict)
        cls_preds = mlp_rows(self.cls_center_layers, feats)
        box_preds = mlp_rows(self.box_center_layers, feats)
        ret = {'center_cls_preds': cls_preds, 'center_box_preds': box_preds,
               'centers_xyz': batch_dict['centers_xyz'], 'frame_valid': batch_dict['frame_valid']}
        if self.training:
            for key in ('vote_seeds', 'vote_offsets', 'encoder_xyz', 'sa_ins_preds'):
                ret[key] = batch_dict[key]
            ret.update(self.assign_targets(batch_dict))
        if not self.training or self.predict_boxes_when_training:
            xyz = batch_dict['centers_xyz'].reshape(-1, 3)
            pred_cls = cls_preds.argmax(dim=-1) + 1
            batch_dict['batch_cls_preds'] = cls_preds
            batch_dict['batch_box_preds'] = self.box_coder.decode_torch(box_preds, xyz, pred_cls)
            batch_dict['batch_index'] = batch_dict['ctr_batch_idx']
            batch_dict['cls_preds_normalized'] = False
        self.forward_ret_dict = ret
        return batch_dict

    # ------------------------------------------------------------------------------------------- targets
    def assign_targets(self, batch_dict):
        """All training targets (coordinates detached).

        Returns a dict: ``vote_cls_labels`` (B, Nv) and ``vote_center_targets`` (B, Nv, 3) on the seeds;
        ``center_cls_labels`` / ``center_box_labels`` / ``center_gt_boxes`` / ``center_centerness`` on the centres
        (:meth:`assign_center_targets`); ``sa_cls_labels`` / ``sa_centerness`` (per layer, None where the layer has no
        logits) and ``gt_class_counts`` (GT boxes per class in the batch)."""
        gt_boxes = batch_dict.get('gt_boxes', None)
        if gt_boxes is None:
            raise ValueError("IASSD_Head: training needs batch_dict['gt_boxes'] (B, M, 8)")
        if not isinstance(gt_boxes, torch.Tensor):
            raise ValueError(f"IASSD_Head: batch_dict['gt_boxes'] is a {type(gt_boxes).__name__}, not a tensor; call "
                             'pdmssd.models.load_data_to_device(batch_dict, device) before the model')
        if gt_boxes.dim() != 3 or gt_boxes.shape[-1] != 8:
            raise ValueError(f"IASSD_Head: batch_dict['gt_boxes'] must be (B, M, 8) = box + 1-based class id, "
                             f'got {tuple(gt_boxes.shape)}')
        if gt_boxes.shape[1] and values_known(gt_boxes) and int(gt_boxes[..., 7].max()) > self.num_class:
            raise ValueError(f'IASSD_Head: gt_boxes hold class id {int(gt_boxes[..., 7].max())} but the model has '
                             f'{self.num_class} classes (frames {batch_dict.get("frame_id")})')
        gt_boxes = gt_boxes.to(batch_dict['centers_xyz'].dtype)
        valid = batch_dict['frame_valid']
        tc = self.model_cfg.TARGET_CONFIG
        out = {}
        vt = assign_points_to_boxes(batch_dict['vote_seeds'], gt_boxes, extend_width=tc.VOTE_EXTRA_WIDTH,
                                    frame_valid=valid)
        out['gt_class_counts'] = [host_item((gt_boxes[..., 7] == c).sum()) for c in range(1, self.num_class + 1)]
        out['vote_cls_labels'] = vt['point_cls_labels']
        out['vote_center_targets'] = vt['gt_of_points'][..., :3]
        out.update(self.assign_center_targets(batch_dict['centers_xyz'], gt_boxes, valid))
        sa_labels, sa_ctr = [], []
        for k, preds in enumerate(batch_dict['sa_ins_preds']):
            if preds is None:
                sa_labels.append(None)
                sa_ctr.append(None)
                continue
            st = assign_points_to_boxes(batch_dict['encoder_xyz'][k + 1], gt_boxes, extend_width=tc.SA_EXTRA_WIDTH,
                                        frame_valid=valid, with_centerness=True)
            sa_labels.append(st['point_cls_labels'])
            sa_ctr.append(st['centerness'])
        out['sa_cls_labels'], out['sa_centerness'] = sa_labels, sa_ctr
        return out

    def assign_center_targets(self, centers_xyz, gt_boxes, frame_valid):
        """Classification / box targets of the centres (B, Nc, 3): ``center_cls_labels`` (B, Nc) (-1 ignored),
        ``center_box_labels`` (B, Nc, 8), ``center_gt_boxes`` (B, Nc, 8), ``center_centerness`` (B, Nc)."""
        t = assign_points_to_boxes(centers_xyz, gt_boxes, ignore_width=self.model_cfg.TARGET_CONFIG.GT_EXTRA_WIDTH,
                                   frame_valid=frame_valid, box_coder=self.box_coder, with_centerness=True)
        return {'center_cls_labels': t['point_cls_labels'], 'center_box_labels': t['point_box_labels'],
                'center_gt_boxes': t['gt_of_points'], 'center_centerness': t['centerness']}

    # ------------------------------------------------------------------------------------------- losses
    def get_loss(self, tb_dict=None):
        """Total loss and per-term values. Returns (loss scalar, tb_dict {name: float})."""
        tb_dict = {} if tb_dict is None else tb_dict
        terms = [self.get_vote_loss, self.get_sa_ins_loss, self.get_center_cls_loss, self.get_center_box_loss]
        if self.model_cfg.LOSS_CONFIG.CORNER_LOSS_REGULARIZATION:
            terms.append(self.get_corner_loss)
        loss = 0.0
        for fn in terms:
            term, tb_dict = fn(tb_dict)
            loss = loss + term
        tb_dict['loss_point'] = host_item(loss)
        tb_dict['loss'] = host_item(loss)
        return loss, tb_dict

    def _cls_loss(self, logits, labels, centerness=None):
        """IA-SSD classification loss of (N, C) logits against (N,) labels (-1 ignored, 0 background, else class id):
        weighted sigmoid BCE of the one-hot (x ``centerness`` (N,) if given) targets, summed / max(P, 1).
        Returns (loss, number of positives P as a python number for the tb_dict)."""
        pos = labels > 0
        n_pos = pos.sum()
        # a tensor divisor (no host read): float32 / float32(P), the same division as by the int max(P, 1)
        w = (labels >= 0).float() / n_pos.clamp(min=1)
        targets = L.soft_class_targets(labels, self.num_class, centerness)
        return L.weighted_sigmoid_bce(logits, targets, w), host_item(n_pos)

    def _center_labels(self):
        """(B*Nc,) centre class labels and their positive mask."""
        labels = self.forward_ret_dict['center_cls_labels'].reshape(-1)
        return labels, labels > 0

    def get_vote_loss(self, tb_dict):
        r = self.forward_ret_dict
        labels = r['vote_cls_labels'].reshape(-1)
        loss = L.vote_loss(r['vote_seeds'].detach().reshape(-1, 3), r['vote_offsets'].reshape(-1, 3),
                           r['vote_center_targets'].reshape(-1, 3), labels, self.num_class)
        loss = loss * self.model_cfg.LOSS_CONFIG.LOSS_WEIGHTS.vote_weight
        tb_dict['loss_vote'] = host_item(loss)
        tb_dict['num_pos_vote'] = host_item((labels > 0).sum())
        return loss, tb_dict

    def get_sa_ins_loss(self, tb_dict):
        """Mean over the layers that have class logits of weight_k * sum_points BCE / max(P_k, 1)."""
        r = self.forward_ret_dict
        lc = self.model_cfg.LOSS_CONFIG
        weights = lc.LOSS_WEIGHTS.ins_aware_weight
        total, n_layers = 0.0, 0
        for k, preds in enumerate(r['sa_ins_preds']):
            if preds is None:
                continue
            soft = r['sa_centerness'][k].reshape(-1) if lc.CENTERNESS_REGULARIZATION_SA else None
            lk, n_pos = self._cls_loss(preds.reshape(-1, self.num_class), r['sa_cls_labels'][k].reshape(-1), soft)
            lk = lk * (weights[k] if k < len(weights) else 0.0)
            tb_dict[f'loss_sa_layer{k}'] = host_item(lk)
            tb_dict[f'num_pos_sa_layer{k}'] = n_pos
            total, n_layers = total + lk, n_layers + 1
        loss = total / max(n_layers, 1) if n_layers else L.zero_with_graph(r['center_cls_preds'])
        tb_dict['loss_sa'] = host_item(loss)
        return loss, tb_dict

    def get_center_cls_loss(self, tb_dict):
        r = self.forward_ret_dict
        lc = self.model_cfg.LOSS_CONFIG
        labels, _ = self._center_labels()
        soft = r['center_centerness'].reshape(-1) if lc.CENTERNESS_REGULARIZATION else None
        loss, n_pos = self._cls_loss(r['center_cls_preds'], labels, soft)
        loss = loss * lc.LOSS_WEIGHTS.point_cls_weight
        tb_dict['loss_cls'] = host_item(loss)
        tb_dict['num_pos_center'] = n_pos
        for c in range(1, self.num_class + 1):
            tb_dict[f'num_pos_center_cls{c}'] = host_item((labels == c).sum())
        self._watch_positives(tb_dict, r['gt_class_counts'])
        return loss, tb_dict

    def _watch_positives(self, tb_dict, gt_counts):
        """Count consecutive iterations in which a class had GT boxes but no positive centre; warn at the limit.
        (Nothing to count without values: fake tensors give NaN counts.)"""
        limit = self.model_cfg.WARN_NO_POSITIVE_ITERS
        for c in range(self.num_class):
            if gt_counts[c] == 0 or gt_counts[c] != gt_counts[c]:
                continue
            if tb_dict[f'num_pos_center_cls{c + 1}'] > 0:
                self._no_pos_iters[c] = 0
                continue
            self._no_pos_iters[c] += 1
            if limit and self._no_pos_iters[c] % limit == 0:
                logger.warning('IASSD_Head: class id %d had GT boxes but 0 positive centres in the last %d training '
                               'iterations; check TARGET_CONFIG widths, MAX_TRANSLATE_RANGE and the point density '
                               'of that class', c + 1, self._no_pos_iters[c])

    def get_center_box_loss(self, tb_dict):
        r = self.forward_ret_dict
        lc = self.model_cfg.LOSS_CONFIG
        lw = lc.LOSS_WEIGHTS
        _, pos = self._center_labels()
        n_pos = pos.sum()
        # 1 / max(P, 1) without a host read: in float64, then rounded to float32, as the python float it replaces
        # was when it multiplied a float32 tensor
        inv64 = 1.0 / n_pos.clamp(min=1).double()
        inv = inv64.float()
        box_labels = r['center_box_labels'].reshape(-1, 8)
        reg, bin_logits, bin_res = self.box_coder.split_code(r['center_box_preds'])
        cw = reg.new_tensor(lw.code_weights)
        diff = L.smooth_l1(reg[pos] - box_labels[pos, :6], lc.BOX_REG_BETA) * cw
        loss_xyzwhl = diff.sum() * inv
        bin_t = box_labels[:, 6].long()
        loss_bin = F.cross_entropy(bin_logits[pos], bin_t[pos], reduction='sum') * inv
        if lc.REFERENCE_RES_LOSS:
            # Reference: mean over every centre (non-positives have bin 0 / residual 0 labels) x sum of w+.
            res_sel = torch.gather(bin_res, 1, bin_t[:, None])[:, 0]
            loss_res = L.smooth_l1(res_sel - box_labels[:, 7], 1.0).mean() * (n_pos * inv64).float()
        else:
            res_sel = torch.gather(bin_res[pos], 1, bin_t[pos][:, None])[:, 0]
            loss_res = L.smooth_l1(res_sel - box_labels[pos, 7], 1.0).sum() * inv
        loss = (loss_xyzwhl + loss_res + lw.dir_weight * loss_bin) * lw.point_box_weight
        if may_be_true(n_pos == 0):   # keep the graph connected on an empty batch (adding +0.0 changes nothing)
            loss = loss + L.zero_with_graph(r['center_box_preds'])
        tb_dict.update({'loss_box': host_item(loss), 'loss_box_xyzwhl': host_item(loss_xyzwhl),
                        'loss_box_bin': host_item(loss_bin), 'loss_box_res': host_item(loss_res)})
        return loss, tb_dict

    def get_corner_loss(self, tb_dict):
        r = self.forward_ret_dict
        lc = self.model_cfg.LOSS_CONFIG
        _, pos = self._center_labels()
        if values_known(pos) and not bool(pos.any()):   # (fake tensors take the general path: same shape)
            loss = L.zero_with_graph(r['center_box_preds'])
        else:
            gt = r['center_gt_boxes'].reshape(-1, 8)[pos]
            if lc.CORNER_LOSS_ANCHOR == 'gt':
                anchor_cls = gt[:, 7].long()
            else:
                anchor_cls = r['center_cls_preds'][pos].argmax(dim=-1) + 1
            # Not detached: the corner loss reaches the votes through the decoded centre (as the reference).
            xyz = r['centers_xyz'].reshape(-1, 3)[pos]
            pred = self.box_coder.decode_torch(r['center_box_preds'][pos], xyz, anchor_cls)
            loss = L.corner_loss(pred, gt[:, :7]).mean()
        loss = loss * lc.LOSS_WEIGHTS.corner_weight
        tb_dict['loss_corner'] = host_item(loss)
        return loss, tb_dict
