"""Test models and scenes for TTA: not part of the library's import path.

``tta_plugin`` itself never imports this package.  Modules:

- ``vggt_arch``: :class:`VGGTArch`, VGGT's architecture of our own at configurable sizes
  (real-sized at :func:`vggt_1b_config`), and :func:`load_trained_small`, the small
  model briefly trained on the rendered drive (weights shipped as package data);
- ``tiny_model``: ``TinyVGGT``, a miniature VGGT-format model, and ``fit_to_scene``;
- ``synthetic``: a rendered driving scene with exact depth and poses, and domain shifts;
- ``chunk_model``: ``TorchChunkModel``, VGGT-Long's ``infer_chunk`` model adapter around
  any VGGT-format module (with the host's no-grad + autocast inference);
- ``torch_swift``: ``TorchSwiftModel``, the in-tree SwiftVGGT loop's model protocol
  around any VGGT-format module.
"""
