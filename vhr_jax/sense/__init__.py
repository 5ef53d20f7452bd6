"""Observation: depth camera, point clouds, voxel filter, crop and the real RGB-D path."""
