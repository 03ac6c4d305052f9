"""Loaded by every Python child of the test suite (tests/conftest.py puts this directory
on PYTHONPATH): the host guard in the child too."""
try:
    import guard

    guard.install()
except Exception:  # noqa: BLE001 - a guard that cannot start must not break the child
    pass
