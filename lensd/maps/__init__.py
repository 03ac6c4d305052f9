"""Making and using place maps: training, calibrating, extending and evaluating a map on
arrays; the demo route's map. Above the files (io), below everything that runs a map."""
