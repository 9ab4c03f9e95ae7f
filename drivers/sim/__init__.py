"""The simulated CiA 402 drive (a maxon EPOS4 object dictionary on a real CAN bus).

- :mod:`.config`: :class:`~.config.SimDriveConfig` (the YAML ``sim:`` section).
- :mod:`.drive`: :class:`~.drive.SimDrive` (imports python-can and canopen), composed of one
  part per protocol: :mod:`.od` (object dictionary, SDO write checks), :mod:`.nmt` (NMT,
  heartbeats, EMCY), :mod:`.pdo` (PDO engine, SYNC), :mod:`.cia402` (power state machine,
  faults) and :mod:`.physics` (current loop, stop ramps, brake, plant).
- :mod:`.faults`: fault injection and the simulator-only objects 0x5F00..0x5F02.
- :mod:`.patient`: the simulated patient (voluntary torque, fatigue, spasticity, spasms, tremor)
  and obstacle (``sim.patient``, 0x5F00:07..09).
- the drive's process entry points (start it as a child process; ``hil sim-drive``) read
  hil's config, so they live above drivers: :mod:`hil.service.sim_launcher`, :mod:`hil.service.sim_cli`.

Nothing heavy is imported here.
"""
