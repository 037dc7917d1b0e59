"""The fast model: a condensed, geometrically nonlinear static solver of the serpentine network.

See :mod:`twin.statics.superelement` (linear condensation of the fine rod) and
:mod:`twin.statics.solver` (assembly and Newton iterations).
"""
