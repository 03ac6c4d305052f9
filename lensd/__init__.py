"""lensd: visual place recognition with LENS on a SynSense Speck2f, as a daemon.

The numerical core (:mod:`lensd.core.network`, :mod:`lensd.core.chip`, :mod:`lensd.core.matching`,
:mod:`lensd.core.metrics`, :mod:`lensd.io.mapfile`) does no I/O beyond what its callers hand it;
the daemon, bus, devices and command line are thin adapters around it.
"""

__version__ = "0.1.0"
