"""The clinician's terminal dashboard: a textual client of the service's control socket.

It never talks to the drive. Modules: :mod:`~hil.dashboard.client` (socket link thread with
reconnect), :mod:`~hil.dashboard.app` (the textual App), :mod:`~hil.dashboard.widgets` (panels and
the braille angle plot), :mod:`~hil.dashboard.cli` (``hil dashboard``). Session reports are made by the service from its
session file (:mod:`hil.service.report`); textual is imported only by the modules that need it.
"""
