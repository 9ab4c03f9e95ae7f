"""The paper's reproduction: the simulation study (simulate), its tables and figures (reproduction)
and ``hil paper``. Uses only :mod:`hil.core`.
"""
