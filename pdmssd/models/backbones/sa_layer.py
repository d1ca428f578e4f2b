"""Set-abstraction layer with multi-scale grouping, D-FPS / ctr-aware top-k sampling and a confidence branch
(IA-SSD, Zhang et al., CVPR 2022).

Padding policy when a stage asks for more points than it gets (``npoint > N``): the sampled index list is the
sampler's result over all N points followed by cyclic repeats (entry j >= N repeats entry j % N). This is the rule
of ``pdmssd.ops.furthest_point_sample`` / ``topk_indices`` and so the same on every backend and device.
"""
import torch
import torch.nn as nn
import torch.nn.functional as F

from pdmssd import ops
from pdmssd.models.model_utils import pointwise
from pdmssd.models.model_utils.host import may_be_true, values_known

SAMPLE_METHODS = ('D-FPS', 'ctr_aware')


def shared_mlp(in_channels, widths, dims=2):
    """Conv{1,2}d 1x1 (no bias) -> BN -> ReLU per width. Returns (nn.Sequential, out_channels)."""
    conv, bn = (nn.Conv2d, nn.BatchNorm2d) if dims == 2 else (nn.Conv1d, nn.BatchNorm1d)
    layers, c = [], in_channels
    for w in widths:
        layers += [conv(c, w, kernel_size=1, bias=False), bn(w), nn.ReLU()]
        c = w
    return nn.Sequential(*layers), c


def gather_xyz(xyz, idx):
    """(B, N, 3), (B, M) long -> (B, M, 3)."""
    return torch.gather(xyz, 1, idx[..., None].expand(-1, -1, xyz.shape[-1]))


def ctr_aware_scores(cls_logits):
    """(B, N, C) raw class logits -> (B, N) sampling score sigmoid(max_c logit) (sigmoid first, as the reference,
    so that saturated scores tie exactly and ties go to the lowest index)."""
    return torch.sigmoid(cls_logits.max(dim=-1)[0])


class SAModuleMSG(nn.Module):
    """One SA stage.

    Args:
        in_channels: feature channels C of the source points (0 = xyz only).
        npoint: number of query centres to sample (-1 = take all source points in order).
        sample_method: 'D-FPS' or 'ctr_aware' (top-k of the source points' class confidences).
        radii, nsamples: one ball-query radius / neighbour count per scale; empty = gather-only stage (the sampled
            source features are passed through, no MLP).
        mlps: one list of widths per scale (input 3 + C).
        aggregation_mlp: widths applied to the concatenated scales (Conv1d + BN + ReLU); [] = none.
        confidence_mlp: widths of the per-point class branch on the output features; [] = no branch.
        num_class: outputs of the confidence branch.
    """

    def __init__(self, in_channels, npoint, sample_method, radii, nsamples, mlps, aggregation_mlp, confidence_mlp,
                 num_class):
        super().__init__()
        self.npoint = npoint
        self.sample_method = sample_method
        self.radii = list(radii)
        self.nsamples = list(nsamples)
        self.mlps = nn.ModuleList()
        out = 0
        for widths in mlps:
            mlp, c = shared_mlp(3 + in_channels, widths, dims=2)
            self.mlps.append(mlp)
            out += c
        self.gather_only = len(self.radii) == 0
        if self.gather_only:
            out = in_channels
        self.aggregation_layer = None
        if aggregation_mlp:
            self.aggregation_layer, out = shared_mlp(out, aggregation_mlp, dims=1)
        self.out_channels = out
        self.confidence_layers = None
        if confidence_mlp:
            body, c = shared_mlp(out, confidence_mlp, dims=1)
            self.confidence_layers = nn.Sequential(*body, nn.Conv1d(c, num_class, kernel_size=1, bias=True))

    def sample(self, xyz, cls_logits=None, n_valid=None):
        """Query-centre indices (B, npoint) into the source points.

        ``n_valid`` (B,) int numpy array (host values): real points per frame when the frames were padded to a
        common N by cyclic repetition of their own points. D-FPS over such a padded frame picks its real points
        first (a repeat ties with its original, which has the lower index), so only the entries past n_valid differ
        from an unpadded run; they are reset to the cyclic rule (entry j repeats entry j % n_valid), which makes the
        result batch-independent."""
        B, N, _ = xyz.shape
        if self.npoint == -1:
            return torch.arange(N, device=xyz.device).expand(B, N)
        if self.sample_method == 'D-FPS':
            idx = ops.furthest_point_sample(xyz.detach().contiguous(), self.npoint)
            if n_valid is not None:
                j = torch.arange(self.npoint, device=idx.device)
                for b, n in enumerate(n_valid.tolist()):
                    if n < self.npoint:
                        idx[b] = idx[b, j % max(n, 1)]
            return idx
        if cls_logits is None:
            raise ValueError("SAModuleMSG: 'ctr_aware' sampling needs the class logits of the source points; the "
                             "layer that produced them must have CONFIDENCE_MLPS")
        # float32 scores: under autocast the logits are half precision, which the top-k op does not take
        return ops.topk_indices(ctr_aware_scores(cls_logits.detach().float()).contiguous(), self.npoint)

    def forward(self, xyz, features, ctr_xyz=None, cls_logits=None, n_valid=None):
        """
        Args:
            xyz: (B, N, 3) source points; features: (B, C, N) or None (C = 0).
            ctr_xyz: (B, M, 3) query centres given from outside (CTR_INDEX); sampling is skipped.
            cls_logits: (B, N, num_class) source-point logits for 'ctr_aware' sampling.
            n_valid: (B,) real points per frame of a cyclically padded input (see :meth:`sample`).
        Returns:
            new_xyz (B, M, 3), new_features (B, C_out, M), cls_preds (B, M, num_class) or None.
        """
        if ctr_xyz is None:
            idx = self.sample(xyz, cls_logits, n_valid)
            new_xyz = gather_xyz(xyz, idx)
        else:
            idx, new_xyz = None, ctr_xyz
        if self.gather_only:
            if idx is None:
                raise ValueError('SAModuleMSG: a gather-only stage (no RADIUS) cannot take external centres')
            new_features = ops.gather_operation(features.contiguous(), idx) if features is not None else \
                xyz.new_zeros((xyz.shape[0], 0, idx.shape[1]))
        elif pointwise.current_layout(self.training) == 'rows':
            return (new_xyz,) + self._msg_rows(xyz, features, new_xyz)
        else:
            new_features = self._group_channels_first(xyz, features, new_xyz)
        if self.aggregation_layer is not None:
            new_features = self.aggregation_layer(new_features)
        cls_preds = self.confidence_layers(new_features).transpose(1, 2) if self.confidence_layers is not None else None
        return new_xyz, new_features, cls_preds

    def _group_channels_first(self, xyz, features, new_xyz):
        """Reference layout: grouped (B, 3 + C, M, K) -> Conv2d MLP -> max over K. Returns (B, C_out, M)."""
        src_t = xyz.detach().transpose(1, 2).contiguous()
        scales = []
        for radius, k, mlp in zip(self.radii, self.nsamples, self.mlps):
            nb, count = ops.ball_query(radius, k, xyz.detach().contiguous(), new_xyz.detach().contiguous(),
                                       return_count=True)
            # Relative xyz keeps the gradient path to the centres (votes); the sources carry none.
            grouped = ops.grouping_operation(src_t, nb) - new_xyz.transpose(1, 2)[..., None]
            if features is not None and features.shape[1] > 0:
                grouped = torch.cat([grouped, ops.grouping_operation(features.contiguous(), nb)], dim=1)
            # An empty ball (never the case in the reference config) gives zero input, not point 0's data. The
            # mask is applied only when needed: multiplying by 1 changes no bit, but costs a pass forward and back.
            empty = count == 0
            if may_be_true(empty):
                grouped = grouped * (~empty)[:, None, :, None].to(grouped.dtype)
            scales.append(mlp(grouped).max(dim=-1)[0])
        return torch.cat(scales, dim=1)

    # Inference runs each scale in blocks of about this many grouped rows, so that a block's activations stay in
    # cache from one layer to the next (the layers are memory-bound at the small widths of the first stages).
    # 8192 rows ran IA-SSD on a real frame 6 % faster than 32768 (2 threads, docs/performance.md's machine).
    BLOCK_ROWS = 8192

    @staticmethod
    def _first_layer_rows(layer, xyz_rows, point_part, ctr, flat, empty, centre=None, relu=False):
        """First MLP layer of one scale for L centres: (L*K, W1) pre-activations (activations when ``relu``).

        W [x_j - c; f_j] + b is split as (W_f f_j + b) + W_x (x_j - c): the feature part ``point_part`` is computed
        once per source point (N rows instead of M*K) and the grouping gathers those rows, i.e. it writes exactly
        what the next matmul reads; the xyz part stays relative to the centre, so no large coordinates cancel
        (``ops.group_first_layer``: at inference one pass of a compiled kernel).

        Args:
            xyz_rows: (B*N, 3) source xyz; point_part: (B*N, W1) W_f f_j + b of every source point, or None when
                the sources have no features; ctr: (L, 3) centres; flat: (L, K) neighbour rows into the B*N
                sources; empty: (L,) balls without any neighbour.
            centre: None, or (R,) long: then ``flat`` is (R, 1), one row per listed neighbour, and row r belongs to
                centre ``centre[r]`` of ``ctr`` / ``empty`` (the compact rows of :meth:`_scale_rows`).
            relu: apply the ReLU that follows the layer (the caller has checked that one does, with no BatchNorm
                between).
        """
        L, K = flat.shape
        w_xyz = layer.weight.reshape(layer.weight.shape[0], -1)[:, :3]
        idx = flat.reshape(-1)
        if point_part is None:
            rel = (xyz_rows.index_select(0, idx).view(L, K, 3) - ctr.view(L, 1, 3)).view(-1, 3) if centre is None \
                else xyz_rows.index_select(0, idx) - ctr.index_select(0, centre)
            pre = F.linear(rel, w_xyz, layer.bias)
            pre = torch.relu_(pre) if relu else pre
        elif centre is None:
            pre = ops.group_first_layer(point_part, xyz_rows, ctr, idx, w_xyz, k=K, relu=relu)
        else:
            pre = ops.group_first_layer(point_part, xyz_rows, ctr, idx, w_xyz, centre=centre, relu=relu)
        # An empty ball sees zero input (see _group_channels_first). The test only skips a no-op where; without
        # values to test (a traced graph, fake tensors) the where is always applied.
        if centre is not None:
            empty = empty.index_select(0, centre)
        if may_be_true(empty):
            fill = layer.bias if layer.bias is not None else pre.new_zeros(pre.shape[1])
            fill = torch.relu(fill) if relu else fill
            rows = pre.view(len(empty), -1, pre.shape[1])
            pre = torch.where(empty.view(-1, 1, 1), fill.to(pre.dtype), rows).view(-1, pre.shape[1])
        return pre

    # A ball with fewer than K points repeats its first neighbour in the empty slots (the ball query's rule), so
    # those rows equal the ball's first row and cannot change its max. On the CPU, where at most this share of the
    # slots holds distinct neighbours (sparse scenes, the far range), each scale's MLP runs on the distinct rows
    # only and a segment max pools them: the same maxima of the same rows with fewer matmul rows. In training each
    # ball's first row carries the weight of its copies in the BatchNorm statistics (pointwise.batchnorm_rows), so
    # the statistics, the losses and the gradients are those of the dense rows up to float rounding. Denser inputs
    # keep the dense path, whose fixed-size max-pool is cheaper than a segment max.
    COMPACT_FILL = 0.7

    def _compact_slots(self, nb, count):
        """(slots (R,) long into the B*M*K grouped rows, their centres (R,) long, lengths (B*M,) long, weights
        (R,) float: copies each row stands for) of the distinct neighbours when :attr:`COMPACT_FILL` says the scale should skip the
        repeated slots; None for the dense path (also on other devices, where reading the counts would wait for
        the device, and under torch.compile / export)."""
        if nb.device.type != 'cpu' or torch.compiler.is_compiling() or not values_known(count):
            return None
        K = nb.shape[-1]
        lengths = count.reshape(-1).clamp(1, K).long()     # an empty ball keeps its slot 0 (zero input)
        if int(lengths.sum()) > self.COMPACT_FILL * lengths.numel() * K:
            return None
        slots = torch.arange(K, device=nb.device).expand(lengths.numel(), K) < lengths[:, None]
        slots = slots.reshape(-1).nonzero().squeeze(1)
        centre = slots // K
        weights = torch.where(slots % K == 0, (K + 1 - lengths).index_select(0, centre), 1).float()
        return slots, centre, lengths, weights

    @staticmethod
    def _one_pass_layers(mlp, xyz_rows):
        """The layers after the first of a scale that ``ops.group_mlp_max`` runs in one pass with it, or None.

        That is the folded model at inference (Linear-like layers, each followed by a ReLU, no BatchNorm), on
        float32 CPU tensors, where the extension's vectorised kernel runs (``ops.group_mlp_max_fast``): it
        computes only a ball's distinct neighbours and keeps a block's activations in cache, faster than the
        BLAS matmuls one layer at a time (docs/ops.md, docs/performance.md). Elsewhere the layers run one by
        one on the rows, also in traced graphs (torch.compile, export): whether the kernel is vectorised is a
        fact of the tracing machine, which a graph must not bake in."""
        if torch.is_grad_enabled() or xyz_rows.device.type != 'cpu' or xyz_rows.dtype != torch.float32 \
                or torch.compiler.is_compiling() or not ops.group_mlp_max_fast():
            return None
        layers = [m for m in mlp if not isinstance(m, nn.Identity)]
        linears, relus = layers[0::2], layers[1::2]
        if len(layers) < 4 or len(linears) != len(relus) or not all(isinstance(m, nn.ReLU) for m in relus) \
                or not all(isinstance(m, pointwise.LINEAR_LAYERS) and m.weight.dtype == torch.float32
                           for m in linears):
            return None
        return linears[1:]

    def _scale_rows(self, mlp, xyz_rows, feat_rows, new_xyz, nb, count):
        """One scale on the rows layout: (B*M, C_out) max-pooled features (in blocks of centres at inference)."""
        B, M, K = nb.shape
        first = mlp[0]
        # BatchNorm folded away (inference): the first layer's ReLU goes with it, and the MLP goes on after it
        relu = len(mlp) > 2 and isinstance(mlp[1], nn.Identity) and isinstance(mlp[2], nn.ReLU)
        start = 3 if relu else 1
        w = first.weight.reshape(first.weight.shape[0], -1)
        point_part = F.linear(feat_rows, w[:, 3:], first.bias) if feat_rows is not None else None
        n = xyz_rows.shape[0] // B
        flat = (nb.long() + torch.arange(B, device=nb.device).view(B, 1, 1) * n).view(B * M, K)
        ctr, empty = new_xyz.reshape(B * M, 3), (count == 0).view(B * M)
        linears = self._one_pass_layers(mlp, xyz_rows)
        if linears is not None:
            bias = first.bias if first.bias is not None else w.new_zeros(w.shape[0])
            if point_part is None:
                point_part = bias.expand(xyz_rows.shape[0], -1)
            weights = [m.weight.reshape(m.weight.shape[0], -1) for m in linears]
            biases = [m.bias if m.bias is not None else m.weight.new_zeros(m.weight.shape[0]) for m in linears]
            return ops.group_mlp_max(point_part, xyz_rows, ctr, flat, count.reshape(-1), w[:, :3], torch.relu(bias),
                                     weights, biases)
        compact = self._compact_slots(nb, count)
        if compact is not None:
            slots, centre, lengths, weights = compact
            rows = self._first_layer_rows(first, xyz_rows, point_part, ctr, flat.view(-1)[slots].view(-1, 1),
                                          empty, centre, relu)
            return pointwise.mlp_max_rows(mlp, rows, lambda r: torch.segment_reduce(r, 'max', lengths=lengths, axis=0),
                                          start=start, row_weight=weights)

        def block(sl):
            rows = self._first_layer_rows(first, xyz_rows, point_part, ctr[sl], flat[sl], empty[sl], relu=relu)
            return pointwise.mlp_max_rows(mlp, rows, lambda r: pointwise.neighbour_max(r, K), start=start)
        if torch.is_grad_enabled():   # autograd keeps every activation anyway: one block
            return block(slice(None))
        step = max(1, self.BLOCK_ROWS // K)
        return torch.cat([block(slice(i, i + step)) for i in range(0, B * M, step)])

    def _msg_rows(self, xyz, features, new_xyz):
        """Rows layout (see pdmssd.models.model_utils.pointwise): every scale, the aggregation and the confidence
        branch as matmuls on (rows, channels). Returns new_features (B, C_out, M) and cls_preds (B, M, num_class)."""
        B, M = new_xyz.shape[:2]
        xyz_rows = xyz.detach().reshape(-1, 3)
        feat_rows = pointwise.channels_first_to_rows(features) if features is not None and features.shape[1] else None
        scales = []
        for radius, k, mlp in zip(self.radii, self.nsamples, self.mlps):
            nb, count = ops.ball_query(radius, k, xyz.detach().contiguous(), new_xyz.detach().contiguous(),
                                       return_count=True)
            scales.append(self._scale_rows(mlp, xyz_rows, feat_rows, new_xyz, nb, count))
        feats = torch.cat(scales, dim=1) if len(scales) > 1 else scales[0]      # (B*M, C)
        if self.aggregation_layer is not None:
            feats = pointwise.mlp_rows(self.aggregation_layer, feats)
        cls_preds = None
        if self.confidence_layers is not None:
            cls_preds = pointwise.mlp_rows(self.confidence_layers, feats).view(B, M, -1)
        return pointwise.rows_to_channels_first(feats, B), cls_preds
