"""Synthetic RGB-D: textured meshes ray-cast into colour, depth and instance labels, with sensor noise."""
