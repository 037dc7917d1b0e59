"""The optical task of the ``3x3-optical`` sample (paper Fig. 5b-e, Supplementary Note S14): two laser
beams reflected off the node patches onto a screen, their spots imaged by a top camera, and the
loops that overlap them while the central node holds its target (docs/optics.md)."""
