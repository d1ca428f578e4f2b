"""Detection heads (registered in pdmssd.registry.HEADS at import)."""
from pdmssd.models.heads.hybrid_head import PDM_HybridHead  # noqa: F401
from pdmssd.models.heads.ia_ssd_head import IASSD_Head  # noqa: F401
