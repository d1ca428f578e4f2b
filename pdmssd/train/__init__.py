"""Training machinery: OPTIMIZATION schema, optimizers/schedules, checkpoints, loops, NaN guard, distributed.

Importing this package registers the ``OPTIMIZATION`` config section.
"""
from pdmssd.train import optimization  # noqa: F401  (registers the OPTIMIZATION section)
