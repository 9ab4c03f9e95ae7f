"""Configuration: the strict YAML reader and the service's config (loader), the systemd unit check
(unitfile) and the trusted-directory rules (trusted_dirs).
"""
