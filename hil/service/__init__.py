"""The service: the real-time loop and its tick (hilservice, rtloop), the supervisor (safety,
plausibility, stalls), telemetry and session files, the control plane (protocol, control),
the service's command-line tools (run, demo, report, export, bridge) and the simulated
drive's process entry points (sim_cli, sim_launcher).
"""
