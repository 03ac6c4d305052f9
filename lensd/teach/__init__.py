"""Teach and repeat offline: cutting a drive into places, building and extending maps from it."""
