"""Env physics and sensing: terrain, depth camera, elevation map, the Lite3 MJX env."""
