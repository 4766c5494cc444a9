"""Geometry: rigid transforms, camera projection, point clouds."""
