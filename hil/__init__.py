"""rehab-hil: hardware-in-the-loop service for a 1-DoF elbow rehabilitation exoskeleton.

The computational core (plant, state filter, RTOB, estimators, controller) is free of I/O, so
the same code runs in the 1 kHz loop, in the simulated drive and offline. SI units everywhere
inside; drive units appear only in the codecs under :mod:`drivers`.
"""


def _installed_version() -> str:
    """The version setuptools-scm derived from the git tag when this copy was built or installed.

    ``hil/_version.py`` is written by the build (``pip install``, ``python -m build``); a source
    tree that was never installed has none, and says so rather than guess.
    """
    try:
        from hil._version import version

        return str(version)
    except ImportError:
        from importlib.metadata import PackageNotFoundError
        from importlib.metadata import version as dist_version

        try:
            return dist_version("rehab-hil")
        except PackageNotFoundError:
            return "0.0.0+unknown"


__version__ = _installed_version()
"""``hil --version``, and the ``software_version`` in every session file's header."""
