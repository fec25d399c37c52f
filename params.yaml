# somo-data parameters. Every CLI option defaults to the value here; paths are relative to the
# project root (the folder holding this file). DVC stages list the keys they read.
seed: 0

hands:
  dir: data/hands              # one sub-folder per hand: a URDF (+ meshes), optional hand.yaml
  store: artifacts/hands.zarr
  manifest: artifacts/hands.parquet
  n_points: 512                # K surface points (+ normals) per token link, every link alike

prior:
  dir: artifacts/prior         # <hand>.zarr per hand
  n: 20000                     # FK samples per hand
  alpha_low: 0.1               # open/close blend α ~ U(alpha_low, alpha_high), shared by all joints
  alpha_high: 0.9
  sigma: 0.1                   # per-joint Gaussian noise, fraction of the joint range
  root_rotation: uniform       # uniform (Haar on SO(3)) | euler (XYZ angles ~ U[-π, π]³, the paper)
  chunk: 8192                  # samples per Zarr chunk and per FK batch
  device: auto                 # auto (CUDA when present) | cpu | cuda
