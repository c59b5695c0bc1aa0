"""Fields: what is at a point (density, colour), apart from how rays sample and render them.

As in nerfstudio, a *field* maps points (and view directions) to density and colour, and a
*model* (:mod:`pipeline.models`) decides where along each ray to ask it and composites the
answers with :mod:`pipeline.render`.

* :mod:`pipeline.fields.mlp`: the classic NeRF's MLP (:class:`MLPField`);
* :mod:`pipeline.fields.vm`: TensoRF's factorised grids and colour decoders (:class:`TensoRFField`);
* :mod:`pipeline.fields.baked`: a fixed field's values stored at grid points for fast renders.
"""

from pipeline.fields.mlp import MLPField
from pipeline.fields.vm import TensoRFField

__all__ = ["MLPField", "TensoRFField"]
