"""Patients: the pseudonymous parameter history (store) and ``hil patients``."""
