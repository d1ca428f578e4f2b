"""Point backbones (registered in pdmssd.registry.BACKBONES at import).

Every module of this folder is imported (and so registered) with the package: a new file needs no edit here.
"""
from pdmssd.registry import import_submodules

import_submodules(__name__, __path__)
from pdmssd.models.backbones.ia_ssd_backbone import IASSD_Backbone  # noqa: E402,F401  (public names)
from pdmssd.models.backbones.sa_layer import SAModuleMSG  # noqa: E402,F401  (public names)
from pdmssd.models.backbones.vote_layer import VoteLayer  # noqa: E402,F401  (public names)
