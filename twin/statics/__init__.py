"""The fast model: a condensed, geometrically nonlinear static solver of the serpentine network.

See :mod:`metatwin.twin.statics.superelement` (linear condensation of the fine rod) and
:mod:`metatwin.twin.statics.solver` (assembly and Newton iterations).
"""
