"""The pure core: the plant, the observer (RTOB), the estimators, the state filters, the
controller, feed-forward, anthropometry, metrics and stability analysis, and the checks and
types everything shares (validate, params, patient_id).

No I/O, no clocks, no threads, no drivers: it imports nothing of ``hil`` but
:mod:`hil.errors` (an import-linter contract in pyproject.toml says so). It is also the
bottom package ``drivers`` shares its types through.
"""
