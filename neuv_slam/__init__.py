"""neuv-slam: dense RGB-D SLAM on neural multiresolution voxels (hashMV + VDF), in pure PyTorch.

Subpackages: `datasets` (loaders, one Frame type), `map` (hashMV), `field` (VDF), `render`,
`mesh`, `metrics`, `slam` (the algorithm), `runs` (run folders), `experiments`. Entry point: `python -m neuv_slam.run CONFIG`.
Heavy subpackages are not imported here, so `import neuv_slam` stays cheap.
"""

__all__ = ["__version__"]

__version__ = "0.1.0"
