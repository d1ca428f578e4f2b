"""Detection heads (registered in pdmssd.registry.HEADS at import).

Every module of this folder is imported (and so registered) with the package: a new file needs no edit here.
"""
from pdmssd.registry import import_submodules

import_submodules(__name__, __path__)
from pdmssd.models.heads.hybrid_head import PDM_HybridHead  # noqa: E402,F401  (public names)
from pdmssd.models.heads.ia_ssd_head import IASSD_Head  # noqa: E402,F401  (public names)
