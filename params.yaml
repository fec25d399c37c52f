# somo-data parameters. Every CLI option defaults to the value here; paths are relative to the
# project root (the folder holding this file). DVC stages list the keys they read.
seed: 0

hands:
  dir: data/hands              # one sub-folder per hand: a URDF (+ meshes), optional hand.yaml
  store: artifacts/hands.zarr
  manifest: artifacts/hands.parquet
  n_points: 512                # K surface points (+ normals) per token link, every link alike

objects:
  dir: data/objects            # <dataset>/<name>/ folders: a mesh (+ optional object.yaml)
  store: artifacts/objects.zarr
  manifest: artifacts/objects.parquet
  cache: .cache/decomposition  # convex decompositions by mesh hash (survives reruns)
  n_points: 65536              # surface samples (+ normals) per object
  density: 500.0               # kg/m³ (D(R,O)'s value); object.yaml may override
  sdf_resolution: 64           # signed-distance grid points along the longest side
  sdf_margin: 0.02             # m of grid beyond the bounding box
  decomposition:
    method: coacd              # coacd | vhacd
    threshold: 0.1             # CoACD concavity threshold (smaller: more, tighter parts)
    max_parts: 16
    preprocess_resolution: 30
    mcts_iterations: 60        # CoACD search budget (its default 150 is ~3x slower)
    mcts_depth: 2

grasps:
  dir: artifacts/grasps        # `import` default output: <source stem>.parquet (+ .rejects.parquet, .cmap.zarr)
  split: ""                    # split JSON {"train": [...], "validate": [...]} by object name; "" = every object unassigned
  format: auto                 # auto (tuple arity + q length) | cmap | cmap-filtered | multidex
  tolerance: 1.0e-3            # rad or m a joint may lie outside its URDF limit (kept, reported); beyond → rejects
  hand_map: {}                 # robot name in the files → hand in the store, e.g. {allegro: cmap_allegro}
  imports: {}                  # `grasps@NAME` DVC stages: NAME: {source: FILE.pt, split: FILE.json, format: auto}

prior:
  dir: artifacts/prior         # <hand>.zarr per hand
  n: 20000                     # FK samples per hand
  alpha_low: 0.1               # open/close blend α ~ U(alpha_low, alpha_high), shared by all joints
  alpha_high: 0.9
  sigma: 0.1                   # per-joint Gaussian noise, fraction of the joint range
  root_rotation: uniform       # uniform (Haar on SO(3)) | euler (XYZ angles ~ U[-π, π]³, the paper)
  chunk: 8192                  # samples per Zarr chunk and per FK batch
  device: auto                 # auto (CUDA when present) | cpu | cuda
