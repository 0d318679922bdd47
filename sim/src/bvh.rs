//! Bounding-volume hierarchy over a triangle mesh for ray casting.
