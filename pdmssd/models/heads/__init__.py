"""Detection heads (registered in pdmssd.registry.HEADS at import)."""
import importlib.util

from pdmssd.models.heads.ia_ssd_head import IASSD_Head  # noqa: F401

if importlib.util.find_spec('pdmssd.models.heads.hybrid_head') is not None:
    from pdmssd.models.heads import hybrid_head  # noqa: F401
