"""The numerical core: arrays in, arrays out; no files, no bus, no devices."""
