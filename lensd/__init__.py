"""lensd: visual place recognition with LENS on a SynSense Speck2f, as a daemon.

The folders are the layers, lowest first; each imports only those before it (checked by
``tests/test_layout.py``):

- :mod:`lensd.core` the numerical core: chip numerics, networks, matching, metrics, the
  pose track, events in memory and the DVS front end. Arrays in, arrays out; no I/O.
- :mod:`lensd.io` files: event files, frames, datasets, the map file, ``.pth`` models,
  recordings, the synthetic route.
- :mod:`lensd.maps` making and using maps: training, calibrating, extending, evaluating.
- :mod:`lensd.teach` teach and repeat offline: cutting drives into places, building maps.
- :mod:`lensd.ros` ROS 2 formats and positions from ROS 2 topics.
- :mod:`lensd.config` the configuration; :mod:`lensd.bus` zenoh and the message protocol.
- :mod:`lensd.devices` the Speck2f devkit (samna) and the software Speck.
- :mod:`lensd.daemon` the daemon: its loop, the map loader and its outputs.
- :mod:`lensd.cli` every ``lensd`` command.
"""
from importlib import metadata as _metadata

try:  # the version lives in one place: the package metadata (pyproject.toml)
    __version__ = _metadata.version("lensd")
except _metadata.PackageNotFoundError:  # a source tree that was never installed
    __version__ = "0+unknown"
