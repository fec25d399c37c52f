# somo-data pipeline. `dvc repro` runs every stage whose inputs changed.
# Stages read parameters from params.yaml; each lists only the keys it reads.
#
# Hands are not a foreach/matrix list on purpose: DVC expands foreach from a list written in
# dvc.yaml/params.yaml, so a hand folder dropped into data/hands/ would need an edit before it
# ran. Instead `hands` covers every folder and `prior` is incremental per hand (it skips a hand
# whose content hash and parameters are unchanged; its output folder persists between runs).
stages:
  hands:
    cmd: somo-data hands build
    deps:
      - data/hands
      - pipeline/urdf_model.py
      - pipeline/mesh_paths.py
      - pipeline/hand_folder.py
      - pipeline/hand_model.py
      - pipeline/link_geometry.py
      - pipeline/closing.py
      - pipeline/kinematics.py
      - pipeline/hand_record.py
      - pipeline/hands_store.py
      - pipeline/zarr_store.py
      - stages/hands.py
      - schemas/hands.py
    params:
      - seed
      - hands.dir
      - hands.store
      - hands.manifest
      - hands.n_points
    outs:
      - artifacts/hands.zarr
      - artifacts/hands.parquet

  objects:
    cmd: somo-data objects build
    deps:
      - data/objects
      - pipeline/object_folder.py
      - pipeline/object_geometry.py
      - pipeline/object_sdf.py
      - pipeline/convex_decomposition.py
      - pipeline/object_record.py
      - pipeline/objects_store.py
      - pipeline/zarr_store.py
      - stages/objects.py
      - schemas/objects.py
    params:
      - seed
      - objects
    outs:
      - artifacts/objects.zarr
      - artifacts/objects.parquet

  # One stage per configured source (none by default: the default pipeline makes its own data).
  grasps:
    foreach: ${grasps.imports}
    do:
      cmd: somo-data import --source ${item.source} --split ${item.split} --format ${item.format} --out ${grasps.dir}/${key}/grasps.parquet
      deps:
        - ${item.source}
        - ${item.split}
        - artifacts/hands.zarr
        - pipeline/cmap_formats.py
        - pipeline/torch_file.py
        - pipeline/rotations.py
        - stages/grasps.py
        - schemas/grasps.py
      params:
        - grasps.tolerance
        - grasps.hand_map
        - hands.store
      outs:
        - ${grasps.dir}/${key}

  prior:
    cmd: somo-data prior
    deps:
      - artifacts/hands.zarr
      - pipeline/kinematics.py
      - pipeline/prior.py
      - pipeline/rotations.py
      - stages/prior.py
      - schemas/prior.py
    params:
      - seed
      - hands.store
      - prior
    outs:
      - artifacts/prior:
          persist: true

  # The default dataset: grasps synthesised for every hand x every object, then the stability
  # filter; `artifacts/filter/grasps.parquet` keeps every row, `stable` marks the dataset.
  augment:
    cmd: somo-data augment
    deps:
      - artifacts/hands.zarr
      - artifacts/objects.zarr
      - pipeline/contact_candidates.py
      - pipeline/grasp_energy.py
      - pipeline/grasp_synthesis.py
      - pipeline/grasp_table.py
      - pipeline/kinematics.py
      - pipeline/object_sdf.py
      - stages/augment.py
      - schemas/grasps.py
    params:
      - seed
      - hands.store
      - objects.store
      - augment
    outs:
      - artifacts/augment/grasps.parquet

  # A killed run resumes: finished work units stay in artifacts/filter/.grasps.parquet.parts/
  # (not a DVC output) until the output is written. filter.workers is not a dependency: the
  # result does not depend on it.
  filter:
    cmd: somo-data filter
    deps:
      - artifacts/augment/grasps.parquet
      - artifacts/hands.zarr
      - artifacts/objects.zarr
      - data/hands
      - pipeline/physics_assets.py
      - pipeline/physics_bodies.py
      - pipeline/grasp_closing.py
      - pipeline/stability.py
      - pipeline/filter_runner.py
      - stages/filter.py
      - schemas/grasps.py
    params:
      - hands.store
      - hands.dir
      - objects.store
      - filter.input
      - filter.out
      - filter.chunk
      - filter.dataset_mode
      - filter.hull_vertices
      - filter.protocol
    outs:
      - artifacts/filter/grasps.parquet

  # The frozen shape encoder. Its corpus (pipeline/shape_corpus.py) comes from pybullet_data and
  # the project's generators only, never from data/hands: adding a hand does not retrain it.
  encoder:
    cmd: somo-data encoder pretrain
    deps:
      - pipeline/shape_corpus.py
      - pipeline/shape_encoder.py
      - pipeline/shape_frames.py
      - pipeline/shape_pretraining.py
      - pipeline/encoder_checkpoint.py
      - pipeline/hand_generator.py
      - pipeline/object_generator.py
      - pipeline/link_geometry.py
      - stages/encoder.py
    params:
      - seed
      - encoder
    outs:
      - artifacts/encoder/encoder.safetensors
      - artifacts/encoder/encoder.json:
          cache: false

  # One store per hand / object, keyed by (inputs, encoder digest, parameters): a rerun after a
  # new hand embeds only that hand (the folder persists between runs).
  embed:
    cmd: somo-data embed
    deps:
      - artifacts/hands.zarr
      - artifacts/objects.zarr
      - ${embed.checkpoint}
      - pipeline/embedding.py
      - pipeline/shape_encoder.py
      - pipeline/shape_frames.py
      - pipeline/encoder_checkpoint.py
      - stages/embed.py
      - schemas/embeddings.py
    params:
      - seed
      - hands.store
      - objects.store
      - embed
    outs:
      - artifacts/embed:
          persist: true
