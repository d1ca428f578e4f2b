"""PDM-SSD detector: IA-SSD backbone -> PDM neck -> hybrid head (Liang et al., "PDM-SSD", Sec. 3).

Forward (one switch, ``MODEL.NECK.MODE``):

    backbone.encode  -> encoder stack up to F4 (the entry read by the vote layer)
    backbone.vote    -> votes (B, 256, 3); f4_xyz (B, 256, 3), f4_features (B, 256, 256) for the neck
    neck             -> BEV map, dilated mask, heatmap        [training always; inference only in 'joint']
    head.build_centers: votes (+ top-K heatmap cells in 'joint') -> centres (B, 256 [+ K], 3)
    backbone.aggregate(centres) -> head -> losses (+ loss_heatmap in training) / post-processing

The joint / auxiliary switch is ``self.pdm_mode`` in code (the neck's and the head's too); ``mode`` of the
detector template is OpenPCDet's 'TRAIN' / 'TEST'. A variant that weighs the losses differently overrides
:meth:`combine_losses`.

In 'auxiliary' mode inference is IA-SSD's forward exactly: the neck is not called, the head has IA-SSD's modules,
and the state dict minus the ``neck.`` entries loads into an ``IASSD`` model (see :meth:`ia_ssd_state_dict`).
"""
from pdmssd.config import REQUIRED, ConfigError, Key
from pdmssd.models.detectors.ia_ssd import IASSD
from pdmssd.registry import DETECTORS, HEADS


@DETECTORS.register('PDMSSD')
class PDMSSD(IASSD):
    """PDM-SSD: IA-SSD backbone, PDM neck and hybrid head; MODEL.NECK.MODE selects joint or auxiliary learning.

    Training returns ``({'loss'}, tb_dict, disp_dict)`` (IA-SSD's terms plus ``loss_heatmap``); eval returns
    ``(pred_dicts, recall_dict)``.
    """
    MODULE_TOPOLOGY = ['backbone_3d', 'neck', 'point_head']
    CONFIG_KEYS = {
        **IASSD.CONFIG_KEYS,
        'NECK': Key(REQUIRED, 'Point Dilation Mechanism neck (its MODE selects joint / auxiliary learning)',
                    module='NECKS'),
    }

    def build_neck(self):
        if self.model_info['point_cloud_range'] is None:
            raise ConfigError('PDMSSD: the neck needs the point cloud range (from the dataset, or pass '
                              'point_cloud_range= to build_detector)')
        neck = super().build_neck()  # input channels: the vote layer's input entry (F4)
        self.pdm_mode = neck.pdm_mode
        return neck

    @property
    def f4_entry(self):
        """Index of F4 in the backbone's encoder stack (the vote layer's input; ``vote`` writes f4_xyz/f4_features
        from it)."""
        bb = self.backbone_3d
        return bb.layer_input[bb.vote_index]

    def build_point_head(self):
        cfg = self.model_cfg.POINT_HEAD
        cls = HEADS.get(cfg.NAME)
        from pdmssd.models.heads.hybrid_head import PDM_HybridHead
        if not issubclass(cls, PDM_HybridHead):
            if self.pdm_mode == 'joint':
                raise ConfigError(f"MODEL.POINT_HEAD.NAME: joint mode (MODEL.NECK.MODE: joint) needs PDM_HybridHead, "
                                  f"got {cfg.NAME!r}")
            return super().build_point_head()
        return HEADS.build(cfg, input_channels=self.model_info['num_point_features'], num_class=self.num_class,
                           predict_boxes_when_training=False, pdm_mode=self.pdm_mode,
                           bev_channels=self.neck.num_bev_features, bev_grid=self.neck.grid)

    @property
    def runs_neck(self):
        """Whether the current forward pass executes the neck."""
        return self.training or self.pdm_mode == 'joint'

    def forward(self, batch_dict):
        bb, head = self.backbone_3d, self.point_head
        bb.encode(batch_dict)
        bb.vote(batch_dict)          # also writes f4_xyz / f4_features, the neck's input
        if self.runs_neck:
            self.neck(batch_dict)
        centers = head.build_centers(batch_dict) if hasattr(head, 'build_centers') else batch_dict['vote_xyz']
        bb.aggregate(batch_dict, centers)
        head(batch_dict)
        if self.training:
            loss_head, tb_dict = head.get_loss()
            loss_hm, tb_dict = self.neck.get_loss(batch_dict, tb_dict)
            loss = self.combine_losses({'head': loss_head, 'heatmap': loss_hm}, tb_dict)
            return {'loss': loss}, tb_dict, {}
        return self.post_processing(batch_dict)

    def combine_losses(self, losses, tb_dict):
        """Total training loss from the named terms: ``head`` (IA-SSD's weighted terms) and ``heatmap`` (already
        times HEATMAP.LOSS_WEIGHT), scalar tensors. Default: their sum. Override to weigh or add terms; entries
        written to ``tb_dict`` are logged."""
        total = None
        for loss in losses.values():
            total = loss if total is None else total + loss
        return total

    def ia_ssd_state_dict(self):
        """State dict without the neck, loadable (strict) into an IASSD model with the same backbone/head config.
        Only meaningful for auxiliary mode (the joint head has extra inputs)."""
        if self.pdm_mode != 'auxiliary':
            raise ValueError('ia_ssd_state_dict: only an auxiliary-mode PDM-SSD shares IA-SSD\'s head')
        return {k: v for k, v in self.state_dict().items() if not k.startswith('neck.')}
