"""IA-SSD backbone: SA encoder with instance-aware (ctr-aware) down-sampling, vote layer, centroid aggregation
(IA-SSD, Zhang et al., CVPR 2022).

The layer list is config driven (``SA_CONFIG``, parallel lists, one entry per layer, in OpenPCDet/IA-SSD style).
A *stack* of (xyz, features) entries is kept: entry 0 is the input cloud and layer k writes entry k + 1.
``LAYER_INPUT[k]`` picks the entry layer k groups from; ``CTR_INDEX[k] != -1`` takes layer k's query centres from
that entry instead of sampling them.

The forward pass is split for PDM-SSD, which inserts pseudo centres between the vote and the aggregation:
``encode`` (layers before the vote layer) -> ``vote`` -> ``aggregate(batch_dict, centers)`` (layers after it; the
layer whose CTR_INDEX names the vote layer's entry groups around ``centers``).

Input points: ``batch_dict['points']`` (sum N, 1 + 3 + C) with the frame index in column 0. Frames normally all have
the same count (the ``sample_points`` processor guarantees it) and are then only reshaped. Frames with different
counts are padded to the largest count by cyclic repetition of their own points (entry j >= n repeats j % n);
a frame with no point becomes one point at the origin with zero features and is marked invalid in
``batch_dict['frame_valid']`` (its points are ignored by the losses and it gets no predictions).
The padding does not change a frame's result: D-FPS indices past a frame's real count are reset to the sampler's
cyclic rule (``SAModuleMSG.sample``), and repeated points in a ball only repeat members under the max-pool, so a
frame gives the same output alone or in a ragged batch (tested).

Padding policy of every sampling stage (npoint > available points): the sampler's result over all points followed by
cyclic repeats, the rule of ``pdmssd.ops.furthest_point_sample`` / ``topk_indices``, identical on every backend.
"""
import numpy as np
import torch
import torch.nn as nn

from pdmssd.config import REQUIRED, ConfigError, Key, resolve_keys
from pdmssd.models.model_utils.host import check_finite, point_layout, values_known
from pdmssd.models.backbones.sa_layer import SAMPLE_METHODS, SAModuleMSG
from pdmssd.models.backbones.vote_layer import VoteLayer
from pdmssd.registry import BACKBONES

SA_CONFIG_KEYS = {
    'LAYER_TYPE': Key(REQUIRED, "per layer: 'SA_Layer' or 'Vote_Layer' (exactly one Vote_Layer)"),
    'NPOINT_LIST': Key(REQUIRED, 'per layer: number of query centres to sample; -1 = all source points in order '
                       '(gather-all; the vote layer and layers with CTR_INDEX use -1)'),
    'SAMPLE_METHOD_LIST': Key(REQUIRED, f"per layer: one of {list(SAMPLE_METHODS)} for sampling layers, 'none' "
                              "otherwise; 'ctr_aware' = top-k of sigmoid(max class logit) of the source points"),
    'RADIUS_LIST': Key(REQUIRED, 'per layer: ball-query radius of each scale in metres; [] = gather-only stage '
                       '(no grouping, no MLP: the sampled source features are passed through)'),
    'NSAMPLE_LIST': Key(REQUIRED, 'per layer: neighbours kept per scale (first in index order, as the CUDA op)'),
    'MLPS': Key(REQUIRED, 'per layer: per-scale lists of shared-MLP widths (input 3 + C); for the vote layer the '
                'list of its hidden widths'),
    'AGGREGATION_MLPS': Key(REQUIRED, 'per layer: widths applied to the concatenated scales; [] = none (must be [] '
                            'for gather-only stages)'),
    'CONFIDENCE_MLPS': Key(REQUIRED, 'per layer: widths of the per-point class-logit branch on the output; [] = no '
                           'branch. A ctr_aware layer needs one on the layer that wrote its source entry'),
    'LAYER_INPUT': Key(REQUIRED, 'per layer k: stack entry grouped from (0 = input cloud, j = output of layer j-1)'),
    'CTR_INDEX': Key(REQUIRED, 'per layer k: -1 = sample centres; j = use stack entry j as query centres'),
    'MAX_TRANSLATE_RANGE': Key([3.0, 3.0, 2.0], 'vote layer: per-axis clamp of the predicted offset (x, y, z) in m'),
}

_LIST_KEYS = ('LAYER_TYPE', 'NPOINT_LIST', 'SAMPLE_METHOD_LIST', 'RADIUS_LIST', 'NSAMPLE_LIST', 'MLPS',
              'AGGREGATION_MLPS', 'CONFIDENCE_MLPS', 'LAYER_INPUT', 'CTR_INDEX')


@BACKBONES.register('IASSD_Backbone')
class IASSD_Backbone(nn.Module):
    """IA-SSD point backbone.

    Args:
        model_cfg: MODEL.BACKBONE_3D config (keys in ``CONFIG_KEYS``).
        input_channels: point features per point *including* xyz (the dataset's ``num_point_features``).
        num_class: outputs of the confidence branches (or ``NUM_CLASS`` in the config; both given must agree).
    Attributes:
        num_point_features: channels of ``centers_features`` (512 for IA-SSD).
        vote_index: index of the vote layer in the layer list.
    """
    CONFIG_KEYS = {
        'SA_CONFIG': Key(REQUIRED, 'the layer list (parallel lists, one entry per layer)', schema=SA_CONFIG_KEYS),
        'USED_FEATURE_CHANNELS': Key(-1, 'extra (non-xyz) point feature channels fed to the first layer: -1 = all '
                                     'that the dataset provides, 0 = xyz only, n = the first n'),
        'NUM_CLASS': Key(None, "outputs of the confidence branches; null = the detector's class count (OpenPCDet forks "
                         'of IA-SSD / PDM-SSD set it here, as their builder passes none)', types=(int,)),
    }

    def __init__(self, model_cfg, input_channels, num_class=None, **kwargs):
        super().__init__()
        self.model_cfg = resolve_keys(model_cfg, self.CONFIG_KEYS, where='MODEL.BACKBONE_3D')
        sa = self.model_cfg.SA_CONFIG
        num_class = self._num_class(self.model_cfg.NUM_CLASS, num_class)
        self.num_class = num_class
        avail = input_channels - 3
        if avail < 0:
            raise ConfigError(f'MODEL.BACKBONE_3D: the dataset gives {input_channels} features per point, need >= 3')
        used = self.model_cfg.USED_FEATURE_CHANNELS
        if used > avail:
            raise ConfigError(f'MODEL.BACKBONE_3D.USED_FEATURE_CHANNELS={used} but the dataset provides only {avail} '
                              f'extra channels per point')
        self.in_feature_channels = avail if used < 0 else used
        self._validate(sa)
        self.layer_input = list(sa.LAYER_INPUT)
        self.ctr_index = list(sa.CTR_INDEX)
        self.vote_index = sa.LAYER_TYPE.index('Vote_Layer')
        channels = [self.in_feature_channels]
        self.SA_modules = nn.ModuleList()
        for k, ltype in enumerate(sa.LAYER_TYPE):
            c_in = channels[self.layer_input[k]]
            if ltype == 'Vote_Layer':
                layer = VoteLayer(c_in, sa.MLPS[k], sa.MAX_TRANSLATE_RANGE)
                channels.append(0)
            else:
                layer = SAModuleMSG(c_in, sa.NPOINT_LIST[k], sa.SAMPLE_METHOD_LIST[k], sa.RADIUS_LIST[k],
                                    sa.NSAMPLE_LIST[k], sa.MLPS[k], sa.AGGREGATION_MLPS[k], sa.CONFIDENCE_MLPS[k],
                                    num_class)
                channels.append(layer.out_channels)
            self.SA_modules.append(layer)
        self.stack_channels = channels
        self.vote_input_channels = channels[self.layer_input[self.vote_index]]
        self.num_point_features = channels[-1]

    def describe(self):
        """Markdown table of the layer list: type, source entry, sampler, npoint, radii, nsample, widths, output."""
        sa = self.model_cfg.SA_CONFIG
        rows = ['| k | type | source | centres | sampler | npoint | radius | nsample | MLPs | agg | conf | out ch |',
                '|---|---|---|---|---|---|---|---|---|---|---|---|']
        for k, t in enumerate(sa.LAYER_TYPE):
            ctr = self.ctr_index[k]
            kind = 'vote' if t == 'Vote_Layer' else ('gather' if not sa.RADIUS_LIST[k] else 'SA')
            sampler = '-' if t == 'Vote_Layer' or ctr != -1 or sa.NPOINT_LIST[k] == -1 else sa.SAMPLE_METHOD_LIST[k]
            centres = f'entry {ctr}' if ctr != -1 else ('seeds' if t == 'Vote_Layer' else 'sampled')
            rows.append(f'| {k} | {kind} | entry {self.layer_input[k]} | {centres} | {sampler} | '
                        f'{sa.NPOINT_LIST[k]} | {sa.RADIUS_LIST[k]} | {sa.NSAMPLE_LIST[k]} | {sa.MLPS[k]} | '
                        f'{sa.AGGREGATION_MLPS[k]} | {sa.CONFIDENCE_MLPS[k]} | {self.stack_channels[k + 1]} |')
        return '\n'.join(rows)

    # ------------------------------------------------------------------------------------------- config checks
    @staticmethod
    def _num_class(from_cfg, given):
        """The class count from the constructor argument and/or MODEL.BACKBONE_3D.NUM_CLASS."""
        if from_cfg is not None and given is not None and from_cfg != given:
            raise ConfigError(f'MODEL.BACKBONE_3D.NUM_CLASS={from_cfg} but the detector has {given} classes')
        n = from_cfg if from_cfg is not None else given
        if n is None or n < 1:
            raise ConfigError('IASSD_Backbone: give num_class (constructor argument) or MODEL.BACKBONE_3D.NUM_CLASS')
        return n

    @staticmethod
    def _validate(sa):
        where = 'MODEL.BACKBONE_3D.SA_CONFIG'
        n = len(sa.LAYER_TYPE)
        for key in _LIST_KEYS:
            if len(sa[key]) != n:
                raise ConfigError(f'{where}.{key} has {len(sa[key])} entries but LAYER_TYPE has {n}: every per-layer '
                                  f'list needs one entry per layer')
        if sa.LAYER_TYPE.count('Vote_Layer') != 1:
            raise ConfigError(f'{where}.LAYER_TYPE must contain exactly one Vote_Layer, got {sa.LAYER_TYPE}')
        for k in range(n):
            t, src, ctr = sa.LAYER_TYPE[k], sa.LAYER_INPUT[k], sa.CTR_INDEX[k]
            here = f'{where} layer {k} ({t})'
            if t not in ('SA_Layer', 'Vote_Layer'):
                raise ConfigError(f"{here}: LAYER_TYPE must be 'SA_Layer' or 'Vote_Layer'")
            if not 0 <= src <= k:
                raise ConfigError(f'{here}: LAYER_INPUT={src} must name an existing stack entry in [0, {k}]')
            if ctr != -1 and not 1 <= ctr <= k:
                raise ConfigError(f'{here}: CTR_INDEX={ctr} must be -1 or an existing stack entry in [1, {k}]')
            for key in ('RADIUS_LIST', 'NSAMPLE_LIST', 'MLPS', 'AGGREGATION_MLPS', 'CONFIDENCE_MLPS'):
                if not isinstance(sa[key][k], (list, tuple)):
                    raise ConfigError(f'{here}: {key} entry must be a list (use [] for none), got {sa[key][k]!r}')
            radii, nsamp, mlps = sa.RADIUS_LIST[k], sa.NSAMPLE_LIST[k], sa.MLPS[k]
            method, npoint = sa.SAMPLE_METHOD_LIST[k], sa.NPOINT_LIST[k]
            if t == 'Vote_Layer':
                if radii or nsamp or sa.AGGREGATION_MLPS[k] or sa.CONFIDENCE_MLPS[k] or ctr != -1 or npoint != -1:
                    raise ConfigError(f'{here}: a vote layer takes only MLPS (hidden widths) and LAYER_INPUT; set '
                                      'NPOINT -1, CTR_INDEX -1 and the other lists to []')
                if not all(isinstance(w, int) for w in mlps):
                    raise ConfigError(f'{here}: MLPS must be a flat list of widths, got {mlps}')
                continue
            if not all(isinstance(m, (list, tuple)) for m in mlps):
                raise ConfigError(f'{here}: MLPS entry must be one list of widths per scale, got {mlps}')
            if len(radii) != len(nsamp) or len(radii) != len(mlps):
                raise ConfigError(f'{here}: RADIUS_LIST ({len(radii)}), NSAMPLE_LIST ({len(nsamp)}) and MLPS '
                                  f'({len(mlps)}) must have one entry per scale')
            if not radii and sa.AGGREGATION_MLPS[k]:
                raise ConfigError(f'{here}: gather-only stage (RADIUS_LIST []) cannot have AGGREGATION_MLPS '
                                  f'{sa.AGGREGATION_MLPS[k]} (the reference silently ignores it); set []')
            if ctr != -1:
                if not radii:
                    raise ConfigError(f'{here}: a layer with CTR_INDEX needs grouping (RADIUS_LIST)')
                continue
            if npoint == -1:
                continue
            if not isinstance(npoint, int) or npoint < 1:
                hint = ' (IA-SSD writes [[4096]]; here each entry is a plain int: 4096)' \
                    if isinstance(npoint, list) else ''
                raise ConfigError(f'{here}: NPOINT_LIST entry must be a positive int or -1, got {npoint!r}{hint}')
            if method not in SAMPLE_METHODS:
                hint = " (IA-SSD writes [['D-FPS']]; here each entry is a plain string)" \
                    if isinstance(method, list) else ''
                raise ConfigError(f'{here}: SAMPLE_METHOD {method!r} is not one of {list(SAMPLE_METHODS)}{hint}')
            if method == 'ctr_aware' and (src == 0 or not sa.CONFIDENCE_MLPS[src - 1]):
                raise ConfigError(f"{here}: 'ctr_aware' sampling from stack entry {src} needs CONFIDENCE_MLPS on "
                                  f'layer {src - 1}, which produced it')
        vote = sa.LAYER_TYPE.index('Vote_Layer')
        if vote + 1 >= n:
            raise ConfigError(f'{where}: the vote layer must be followed by a centroid-aggregation SA layer')
        if sa.CTR_INDEX[vote + 1] != vote + 1:
            raise ConfigError(f'{where}: the layer after the vote layer must take the votes as centres '
                              f'(CTR_INDEX[{vote + 1}] = {vote + 1})')

    # ------------------------------------------------------------------------------------------- input
    def split_points(self, batch_dict):
        """batch_dict['points'] (sum N, 4 + C) -> xyz (B, N, 3), features (B, C_used, N) or None, frame_valid (B,),
        and n_valid (B,) real point counts when frames were padded (None when all frames have the same count)."""
        points = batch_dict['points']
        B = int(batch_dict['batch_size'])
        if not isinstance(points, torch.Tensor):
            raise ValueError(f"IASSD_Backbone: batch_dict['points'] is a {type(points).__name__}, not a tensor; call "
                             'pdmssd.models.load_data_to_device(batch_dict, device) before the model')
        if points.dim() != 2 or points.shape[1] < 4:
            shape = tuple(points.shape) if hasattr(points, 'shape') else type(points).__name__
            raise ValueError(f"IASSD_Backbone: batch_dict['points'] must be a (sum N, 1+3+C) tensor with the frame "
                             f'index in column 0, got {shape}')
        avail = points.shape[1] - 4
        if avail < self.in_feature_channels:
            raise ValueError(f'IASSD_Backbone: points have {avail} extra feature channels but the model was built '
                             f'for {self.in_feature_channels}')
        if B == 1 and torch.compiler.is_exporting():
            # One frame traced for deployment (tools/export.py builds the frame column and drops non-finite
            # rows itself): a traced graph cannot branch on values, and the fast path below needs none.
            per = points[None, :, 1:4 + self.in_feature_channels]
            valid = torch.ones(1, dtype=torch.bool, device=points.device)
            xyz = per[..., :3].contiguous()
            feats = per[..., 3:].transpose(1, 2).contiguous() if self.in_feature_channels > 0 else None
            return xyz, feats, valid, None
        data = points[:, 1:4 + self.in_feature_channels]
        layout = self._layout(batch_dict, points[:, :4 + self.in_feature_channels], B)
        check_finite(layout, batch_dict.get('frame_id', None), where='IASSD_Backbone')
        counts = layout.counts
        n_valid = None
        if layout.frames_sorted and B > 0 and counts.min() == counts.max() > 0:
            per = data.view(B, int(counts[0]), -1)
            valid = torch.ones(B, dtype=torch.bool, device=points.device)
        else:
            n_valid = np.maximum(counts, 1)   # host values: the samplers' padding rule reads them
            n_max = int(n_valid.max()) if B else 1
            per = data.new_zeros((B, n_max, data.shape[1]))
            bidx = points[:, 0].long()
            for b in range(B):
                if counts[b]:
                    rows = data[bidx == b]
                    per[b] = rows[torch.arange(n_max, device=rows.device) % int(counts[b])]
            valid = torch.from_numpy(counts > 0).to(points.device)
        xyz = per[..., :3].contiguous()
        feats = per[..., 3:].transpose(1, 2).contiguous() if self.in_feature_channels > 0 else None
        return xyz, feats, valid, n_valid

    @staticmethod
    def _layout(batch_dict, points, B):
        """The :class:`PointLayout` of ``points``: the one ``load_data_to_device`` read on the host, or else read here
        from the tensor (one copy to the host; impossible for fake tensors)."""
        layout = batch_dict.get('point_layout', None)
        if layout is not None and layout.rows == points.shape[0] and len(layout.counts) == B:
            return layout
        if not values_known(points):
            raise ValueError("IASSD_Backbone: batch_dict['points'] has no values to read (a fake or traced tensor) "
                             "and no matching batch_dict['point_layout']; prepare the batch with "
                             'pdmssd.models.load_data_to_device, which reads the layout on the host')
        return point_layout(points, B, batch_dict.get('frame_id', None), where='IASSD_Backbone')

    # ------------------------------------------------------------------------------------------- stages
    def _run_sa(self, k, batch_dict, centers=None):
        xyz_stack, feat_stack, preds = batch_dict['encoder_xyz'], batch_dict['encoder_features'], \
            batch_dict['sa_ins_preds']
        src = self.layer_input[k]
        ctr = self.ctr_index[k]
        ctr_xyz = centers if centers is not None else (xyz_stack[ctr] if ctr != -1 else None)
        src_logits = preds[src - 1] if src > 0 else None
        # Only the input cloud (entry 0) is padded; every later entry has the same size for all frames.
        n_valid = batch_dict.get('input_point_counts') if src == 0 else None
        new_xyz, new_feat, cls = self.SA_modules[k](xyz_stack[src], feat_stack[src], ctr_xyz=ctr_xyz,
                                                    cls_logits=src_logits, n_valid=n_valid)
        xyz_stack.append(new_xyz)
        feat_stack.append(new_feat)
        preds.append(cls)

    def encode(self, batch_dict):
        """Layers before the vote layer. Adds ``encoder_xyz`` (list of (B, N_j, 3)), ``encoder_features`` (list of
        (B, C_j, N_j) or None), ``sa_ins_preds`` (per layer (B, N_k, num_class) logits or None) and
        ``frame_valid`` (B,)."""
        xyz, feats, valid, n_valid = self.split_points(batch_dict)
        batch_dict['frame_valid'] = valid
        batch_dict['input_point_counts'] = n_valid
        batch_dict['encoder_xyz'] = [xyz]
        batch_dict['encoder_features'] = [feats]
        batch_dict['sa_ins_preds'] = []
        for k in range(self.vote_index):
            self._run_sa(k, batch_dict)
        return batch_dict

    def vote(self, batch_dict):
        """The vote layer. Adds ``vote_xyz`` (B, Nv, 3) (clamped votes), ``vote_seeds`` (B, Nv, 3), ``vote_offsets``
        (B, Nv, 3) raw offsets, ``f4_xyz`` / ``f4_features`` (the vote layer's input entry, PDMNeck's input), and
        the flattened OpenPCDet keys ``centers_origin``/``ctr_offsets`` (B*Nv, 4) with the frame index in column 0."""
        k = self.vote_index
        while len(batch_dict['encoder_xyz']) > k + 1:  # a repeated call restarts from the encoder output
            for key in ('encoder_xyz', 'encoder_features', 'sa_ins_preds'):
                batch_dict[key].pop()
        src = self.layer_input[k]
        seeds, feats = batch_dict['encoder_xyz'][src], batch_dict['encoder_features'][src]
        votes, offsets = self.SA_modules[k](seeds, feats)
        batch_dict['encoder_xyz'].append(votes)
        batch_dict['encoder_features'].append(None)
        batch_dict['sa_ins_preds'].append(None)
        batch_dict['vote_seeds'], batch_dict['vote_offsets'], batch_dict['vote_xyz'] = seeds, offsets, votes
        batch_dict['f4_xyz'], batch_dict['f4_features'] = seeds, feats
        batch_dict['centers_origin'] = _flatten_with_batch(seeds.detach())
        batch_dict['ctr_offsets'] = _flatten_with_batch(offsets)
        return batch_dict

    def aggregate(self, batch_dict, centers):
        """Layers after the vote layer, grouping around ``centers`` (B, Nc, 3) (the votes, or votes + pseudo centres).
        Adds ``centers_xyz`` (B, Nc, 3), ``centers`` (B*Nc, 4) (frame index first, frame-major),
        ``centers_features`` (B*Nc, C) and ``ctr_batch_idx`` (B*Nc,)."""
        k0 = self.vote_index + 1
        while len(batch_dict['encoder_xyz']) > k0 + 1:
            for key in ('encoder_xyz', 'encoder_features', 'sa_ins_preds'):
                batch_dict[key].pop()
        for k in range(k0, len(self.SA_modules)):
            self._run_sa(k, batch_dict, centers=centers if self.ctr_index[k] == k0 else None)
        xyz, feat = batch_dict['encoder_xyz'][-1], batch_dict['encoder_features'][-1]
        B, Nc = xyz.shape[:2]
        batch_dict['centers_xyz'] = xyz
        batch_dict['centers'] = _flatten_with_batch(xyz)
        batch_dict['centers_features'] = feat.transpose(1, 2).reshape(B * Nc, -1)
        batch_dict['ctr_batch_idx'] = torch.arange(B, device=xyz.device).repeat_interleave(Nc)
        return batch_dict

    def forward(self, batch_dict):
        """encode -> vote -> aggregate(votes)."""
        self.encode(batch_dict)
        self.vote(batch_dict)
        return self.aggregate(batch_dict, batch_dict['vote_xyz'])


def _flatten_with_batch(t):
    """(B, N, D) -> (B*N, 1 + D) with the frame index in column 0."""
    B, N = t.shape[:2]
    bidx = torch.arange(B, device=t.device, dtype=t.dtype).repeat_interleave(N)[:, None]
    return torch.cat([bidx, t.reshape(B * N, -1)], dim=1)
