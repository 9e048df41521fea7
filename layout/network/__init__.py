"""MonoLayout's torch modules; the rest of :mod:`layout` needs no torch.

* :mod:`layout.network.monolayout` — :class:`~layout.network.monolayout.MonoLayout` (encoder,
  static and dynamic decoders, discriminators) and its checkpoints;
* :mod:`layout.network.resnet` — the ResNet-18 encoder (torchvision's parameter names);
* :mod:`layout.network.blocks` — decoders and discriminators;
* :mod:`layout.network.fused` — the inference copy with batch norms folded in;
* :mod:`layout.network.official` — loading official MonoLayout checkpoints;
* :mod:`layout.network.flip_average`, :mod:`layout.network.averaging` — test-time flip
  averaging and weight averaging.

:class:`MonoLayout` is exported from :mod:`layout`.
"""

__all__: list[str] = []
