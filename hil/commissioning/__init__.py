"""Commissioning: ``hil doctor``, ``hil calibrate`` (with identification) and the fault matrix."""
