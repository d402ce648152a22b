//! Writers for detection results: (N,17) .npy grasp arrays, JSON, PLY scenes for MeshLab. (to be written)
