"""Point backbones (registered in pdmssd.registry.BACKBONES at import)."""
from pdmssd.models.backbones.ia_ssd_backbone import IASSD_Backbone  # noqa: F401
from pdmssd.models.backbones.sa_layer import SAModuleMSG  # noqa: F401
from pdmssd.models.backbones.vote_layer import VoteLayer  # noqa: F401
