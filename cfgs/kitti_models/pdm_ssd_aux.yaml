# PDM-SSD(A), auxiliary learning: the PDM neck and its heatmap loss are used in training only. Inference runs
# no neck code and the head is IA-SSD's, so a trained model has IA-SSD's speed and its weights without the
# `neck.` entries load into an IA-SSD model built from ia_ssd.yaml (PDMSSD.ia_ssd_state_dict()).
# Everything else is pdm_ssd.yaml (the NUM_PSEUDO_CENTERS / PEAK_MAXPOOL / ATTENTION_REDUCTION head keys are
# unused in this mode).
_BASE_CONFIG_: pdm_ssd.yaml

MODEL:
    NECK:
        MODE: auxiliary
