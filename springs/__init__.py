"""fleshforge: springs — the dynamics layer (paper §§4-6), independent of FEM.

Modules: ``cubic`` (C1 target, Eq. 1-3), ``closed_form`` (analytic spring,
Eq. 7-13; ``simulate``), ``sensitivity`` (exact d/d(ks, kd)), ``fit``
(LM / Adam / robust fit, ``SpringParams``), ``runtime`` (per-frame fast path),
``integrators`` (comparison methods), ``plots`` (charts).
"""
