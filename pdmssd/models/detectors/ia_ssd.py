"""IA-SSD detector: IASSD_Backbone -> IASSD_Head -> post-processing."""
from pdmssd.config import REQUIRED, Key
from pdmssd.models.detectors.detector3d_template import Detector3DTemplate
from pdmssd.models.model_utils.post_processing import POST_PROCESSING_KEYS
from pdmssd.registry import DETECTORS


@DETECTORS.register('IASSD')
class IASSD(Detector3DTemplate):
    """Single-stage point detector of Zhang et al. (CVPR 2022). Training returns
    ``({'loss'}, tb_dict, disp_dict)`` with every loss term in ``tb_dict``; eval returns
    ``(pred_dicts, recall_dict)``."""
    MODULE_TOPOLOGY = ['backbone_3d', 'point_head']
    CONFIG_KEYS = {
        'BACKBONE_3D': Key(REQUIRED, 'point backbone', module='BACKBONES'),
        'POINT_HEAD': Key(REQUIRED, 'detection head on the aggregated centres', module='HEADS'),
        'POST_PROCESSING': Key(schema=POST_PROCESSING_KEYS, doc='score threshold and NMS'),
    }

    def forward(self, batch_dict):
        for module in self.module_list:
            batch_dict = module(batch_dict)
        if self.training:
            loss, tb_dict = self.point_head.get_loss()
            return {'loss': loss}, tb_dict, {}
        return self.post_processing(batch_dict)
