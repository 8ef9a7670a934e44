"""shapes: a procedural known-factor benchmark (one coloured shape per 64x64 image, six
independent factors; docs/shapes.md).

Public API: :mod:`envs.shapes.render` (``render.render`` draws factor rows, ``sample_factors``
draws them; the factor vocabulary :data:`FACTORS`, :data:`SHAPES`, :data:`RANGES`) and
:class:`ShapesTask`, the pipeline's task (:mod:`envs.shapes.task`).
"""

from .render import FACTORS, RANGES, SHAPES, sample_factors
from .task import ShapesTask, image_only_overrides

__all__ = ["FACTORS", "RANGES", "SHAPES", "sample_factors", "ShapesTask", "image_only_overrides"]
