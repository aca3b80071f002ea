"""Mesh extraction from the map: masked marching cubes over both voxel levels, PLY output."""

from neuv_slam.mesh.extract import extract_mesh, save_mesh

__all__ = ["extract_mesh", "save_mesh"]
