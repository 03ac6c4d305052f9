"""Files: event files, frames, datasets, the map file, .pth models, recordings, the synthetic route."""
