"""The simulated CiA 402 drive (a maxon EPOS4 object dictionary on a real CAN bus).

- :mod:`.config`: :class:`~.config.SimDriveConfig` (the YAML ``sim:`` section).
- :mod:`.drive`: :class:`~.drive.SimDrive` (imports python-can and canopen).
- :mod:`.faults`: fault injection and the simulator-only objects 0x5F00..0x5F02.
- the drive's process entry points (start it as a child process; ``hil sim-drive``) read
  hil's config, so they live above drivers: :mod:`hil.service.sim_launcher`, :mod:`hil.service.sim_cli`.

Nothing heavy is imported here.
"""
