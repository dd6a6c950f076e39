"""Point clouds in and out of files, one job per module; import from the module that does it.

- validation: `as_points`, the one check of an (N, 3) cloud, and `ValidatedPoints`, a cloud
  already checked that a later `as_points` takes back without its O(N) checks
- readers: `read_point_cloud` (a file, by suffix), `read_point_cloud_bytes` (an upload),
  `SUPPORTED_SUFFIXES`; .npy and x y z text here, the rest through headers and mesh
- headers: PLY and PCD headers and bodies checked for truncation, which open3d does not report
- mesh: open3d's cloud and mesh readers, `sample_mesh`
- voxels: `voxel_downsample`, the voxel grid the feature extractors run on

Every cloud leaving readers is xyz (N, 3) float32, C-contiguous, in the file's (the caller's)
units. Importing this package or any of its modules does not import open3d (slow to import).
"""
