# somo-data pipeline. `dvc repro` runs every stage whose inputs changed.
# Stages read parameters from params.yaml; each lists only the keys it reads. Code deps are the
# packages a stage's module imports (folders: a new or changed module in them reruns the stage),
# so they cannot go stale; tests/test_dvc_deps.py checks every stage's import closure against
# them. The encoder stage lists files instead: retraining it for an unrelated edit in
# pipeline/hands costs ~9 minutes.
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
      - pipeline/core
      - pipeline/geometry
      - pipeline/hands
      - pipeline/store
      - schemas
      - stages/common.py
      - stages/hands.py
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
      - pipeline/core
      - pipeline/geometry
      - pipeline/objects
      - pipeline/store
      - schemas
      - stages/common.py
      - stages/objects.py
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
        - pipeline/core
        - pipeline/geometry
        - pipeline/grasps
        - pipeline/hands
        - pipeline/store
        - schemas
        - stages/common.py
        - stages/grasps.py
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
      - pipeline/core
      - pipeline/geometry
      - pipeline/hands
      - pipeline/store
      - schemas
      - stages/common.py
      - stages/prior.py
    params:
      - seed
      - hands.store
      - prior
    outs:
      - artifacts/prior:
          persist: true

  # The default dataset: grasps synthesised for every hand x every object, then the stability
  # filter; `artifacts/filter/grasps.parquet` keeps every row, `stable` marks the dataset.
  # A killed run resumes: finished (hand, object) pairs stay in
  # artifacts/augment/.grasps.parquet.parts/ (not a DVC output) until the output is written.
  # augment.workers and augment.executor (local processes or Ray tasks) are not dependencies:
  # the result depends on neither.
  augment:
    cmd: somo-data augment
    deps:
      - artifacts/hands.zarr
      - artifacts/objects.zarr
      - pipeline/core
      - pipeline/geometry
      - pipeline/grasps
      - pipeline/hands
      - pipeline/objects
      - pipeline/store
      - pipeline/synthesis
      - schemas
      - stages/common.py
      - stages/augment.py
    params:
      - seed
      - hands.store
      - objects.store
      - augment.out
      - augment.per_object
      - augment.copies
      - augment.objects
      - augment.device
      - augment.synthesis
      - train.split_file
      - train.eval_objects
    outs:
      - artifacts/augment/grasps.parquet
      - artifacts/augment/grasps.cost.json   # CPU/wall time of the run (not in the parquet)

  # A killed run resumes: finished work units stay in artifacts/filter/.grasps.parquet.parts/
  # (not a DVC output) until the output is written. filter.workers and filter.executor (local
  # processes or Ray tasks) are not dependencies: the result depends on neither.
  filter:
    cmd: somo-data filter
    deps:
      - artifacts/augment/grasps.parquet
      - artifacts/hands.zarr
      - artifacts/objects.zarr
      - data/hands
      - pipeline/core
      - pipeline/geometry
      - pipeline/grasps
      - pipeline/hands
      - pipeline/objects
      - pipeline/physics
      - pipeline/store
      - schemas
      - stages/common.py
      - stages/filter.py
    params:
      - hands.store
      - hands.dir
      - objects.store
      - filter.input
      - filter.out
      - filter.chunk
      - filter.dataset_mode
      - filter.hull_vertices
      - filter.simulator
      - filter.protocol
    outs:
      - artifacts/filter/grasps.parquet
      - artifacts/filter/grasps.cost.json   # CPU/wall time of the run (not in the parquet)

  # MultiDex-style growth: every stable grasp of the filter output perturbed grow.copies times
  # and re-optimised (the augment library, from seeds); resumable like augment
  # (artifacts/grow/.grasps.parquet.parts/).
  grow:
    cmd: somo-data grow
    deps:
      - artifacts/filter/grasps.parquet
      - artifacts/hands.zarr
      - artifacts/objects.zarr
      - pipeline/core
      - pipeline/geometry
      - pipeline/grasps
      - pipeline/hands
      - pipeline/objects
      - pipeline/store
      - pipeline/synthesis
      - schemas
      - stages/augment.py
      - stages/common.py
    params:
      - seed
      - hands.store
      - objects.store
      - augment.synthesis
      - grow
    outs:
      - artifacts/grow/grasps.parquet
      - artifacts/grow/grasps.cost.json   # CPU/wall time of the run (not in the parquet)

  # The grown grasps through the same stability test as the filter stage.
  filter-grow:
    cmd: somo-data filter --grasps ${grow.out} --out artifacts/filter_grow/grasps.parquet
    deps:
      - artifacts/grow/grasps.parquet
      - artifacts/hands.zarr
      - artifacts/objects.zarr
      - data/hands
      - pipeline/core
      - pipeline/geometry
      - pipeline/grasps
      - pipeline/hands
      - pipeline/objects
      - pipeline/physics
      - pipeline/store
      - schemas
      - stages/common.py
      - stages/filter.py
    params:
      - hands.store
      - hands.dir
      - objects.store
      - grow.out
      - filter.chunk
      - filter.dataset_mode
      - filter.hull_vertices
      - filter.simulator
      - filter.protocol
    outs:
      - artifacts/filter_grow/grasps.parquet
      - artifacts/filter_grow/grasps.cost.json   # CPU/wall time of the run (not in the parquet)

  # The dataset card: what the filtered dataset holds (report section; users read it first).
  card:
    cmd: somo-data card
    deps:
      - artifacts/filter/grasps.parquet
      - artifacts/filter_grow/grasps.parquet
      - artifacts/filter/grasps.cost.json
      - artifacts/filter_grow/grasps.cost.json
      - artifacts/hands.zarr
      - pipeline/core
      - pipeline/geometry
      - pipeline/grasps
      - pipeline/hands
      - pipeline/store
      - schemas
      - stages/card.py
      - stages/common.py
    params:
      - hands.store
      - card
    outs:
      - artifacts/filter/card.json

  # The frozen shape encoder. Its corpus (pipeline/shape/corpus.py) comes from pybullet_data and
  # the project's generators only, never from data/hands: adding a hand does not retrain it.
  # The corpus leaves out the evaluation objects and their near-duplicates (the encoder never
  # sees a shape the model is judged on), so this stage depends on the split: the objects
  # store (their meshes) and train.eval_objects / train.split_file.
  encoder:
    cmd: somo-data encoder pretrain
    deps:
      - artifacts/objects.zarr
      - pipeline/core/arrow_columns.py
      - pipeline/core/atomic.py
      - pipeline/core/devices.py
      - pipeline/core/errors.py
      - pipeline/core/params.py
      - pipeline/core/seeding.py
      - pipeline/geometry/simplify.py
      - pipeline/geometry/winding.py
      - pipeline/grasps/splits.py
      - pipeline/hands/folder.py
      - pipeline/hands/generator.py
      - pipeline/hands/kinematics.py
      - pipeline/hands/links.py
      - pipeline/hands/mesh_paths.py
      - pipeline/hands/model.py
      - pipeline/hands/urdf.py
      - pipeline/objects/decomposition.py
      - pipeline/objects/folder.py
      - pipeline/objects/generator.py
      - pipeline/objects/mesh.py
      - pipeline/objects/record.py
      - pipeline/objects/sdf.py
      - pipeline/objects/store.py
      - pipeline/shape/checkpoint.py
      - pipeline/shape/corpus.py
      - pipeline/shape/embedding.py
      - pipeline/shape/encoder.py
      - pipeline/shape/frames.py
      - pipeline/shape/pretraining.py
      - pipeline/shape/similarity.py
      - pipeline/store/zarr_groups.py
      - schemas/core.py
      - schemas/grasps.py
      - schemas/objects.py
      - stages/common.py
      - stages/encoder.py
    params:
      - seed
      - encoder
      - objects.store
      - train.eval_objects
      - train.split_file
    outs:
      - artifacts/encoder/encoder.safetensors
      - artifacts/encoder/encoder.json

  # One store per hand / object, keyed by (inputs, encoder digest, parameters): a rerun after a
  # new hand embeds only that hand (the folder persists between runs).
  embed:
    cmd: somo-data embed
    deps:
      - artifacts/hands.zarr
      - artifacts/objects.zarr
      - ${embed.checkpoint}
      - pipeline/core
      - pipeline/geometry
      - pipeline/hands
      - pipeline/objects
      - pipeline/shape
      - pipeline/store
      - schemas
      - stages/common.py
      - stages/embed.py
    params:
      - seed
      - hands.store
      - objects.store
      - embed
    outs:
      - artifacts/embed:
          persist: true

  # SOMO: the denoiser trained on the stable grasps of the training objects (GT path) and on the
  # FK samples of every hand (morphology-prior path); annotation-free hands only in the latter.
  train:
    cmd: somo-data train
    deps:
      - artifacts/filter/grasps.parquet
      - artifacts/filter_grow/grasps.parquet
      - artifacts/hands.zarr
      - artifacts/objects.zarr
      - artifacts/prior
      - artifacts/embed
      - pipeline/core
      - pipeline/geometry
      - pipeline/grasps
      - pipeline/hands
      - pipeline/objects
      - pipeline/shape
      - pipeline/somo
      - pipeline/store
      - schemas
      - stages/common.py
      - stages/train.py
    params:
      - seed
      - hands.store
      - objects.store
      - embed.dir
      - prior.dir
      - train
    outs:
      - artifacts/train/model.safetensors
    plots:
      - artifacts/train/losses.tsv
    metrics:
      - artifacts/train/metrics.json

  # The no-prior ablation (SOMO Fig. 4): the same training with λ = 0, so an annotation-free hand
  # gets no training signal at all; evaluated on the annotation-free hands only.
  train-noprior:
    cmd: somo-data train --prior-weight 0 --out-dir artifacts/train_noprior
    deps:
      - artifacts/filter/grasps.parquet
      - artifacts/filter_grow/grasps.parquet
      - artifacts/hands.zarr
      - artifacts/objects.zarr
      - artifacts/prior
      - artifacts/embed
      - pipeline/core
      - pipeline/geometry
      - pipeline/grasps
      - pipeline/hands
      - pipeline/objects
      - pipeline/shape
      - pipeline/somo
      - pipeline/store
      - schemas
      - stages/common.py
      - stages/train.py
    params:
      - seed
      - hands.store
      - objects.store
      - embed.dir
      - prior.dir
      - train
    outs:
      - artifacts/train_noprior/model.safetensors
    metrics:
      - artifacts/train_noprior/metrics.json
    plots:
      - artifacts/train_noprior/losses.tsv

  # Grasps of every hand on the evaluation objects (never trained on): DDIM + guidance + IK.
  sample:
    cmd: somo-data sample
    deps:
      - artifacts/train/model.safetensors
      - artifacts/hands.zarr
      - artifacts/objects.zarr
      - artifacts/embed
      - pipeline/core
      - pipeline/geometry
      - pipeline/grasps
      - pipeline/hands
      - pipeline/objects
      - pipeline/shape
      - pipeline/somo
      - pipeline/store
      - pipeline/synthesis
      - schemas
      - stages/common.py
      - stages/sample.py
    params:
      - seed
      - hands.store
      - objects.store
      - embed.dir
      - sample
      - augment.synthesis
    outs:
      - artifacts/sample/grasps.parquet

  # The paper's tables on the held-out objects: the model over the guidance sweep, on partial
  # clouds, the no-prior ablation (annotation-free hands), the synthesis baseline; every grasp
  # through the stability test in evaluation mode.
  evaluate:
    cmd: somo-data evaluate
    deps:
      - artifacts/train/model.safetensors
      - artifacts/train_noprior/model.safetensors
      - artifacts/hands.zarr
      - artifacts/objects.zarr
      - artifacts/embed
      - data/hands
      - pipeline/core
      - pipeline/evaluation
      - pipeline/geometry
      - pipeline/grasps
      - pipeline/hands
      - pipeline/objects
      - pipeline/physics
      - pipeline/shape
      - pipeline/somo
      - pipeline/store
      - pipeline/synthesis
      - schemas
      - stages/common.py
      - stages/evaluate.py
    params:
      - seed
      - hands.store
      - hands.dir
      - objects.store
      - embed.dir
      - sample
      - filter.cache
      - filter.hull_vertices
      - filter.simulator
      - filter.protocol
      - augment.synthesis
      - evaluate
    outs:
      - artifacts/evaluate/pairs.parquet
      - artifacts/evaluate/grasps
      - artifacts/evaluate/timings.json
    metrics:
      - artifacts/evaluate/metrics.json
    plots:
      - artifacts/evaluate/success.csv
      - artifacts/evaluate/guidance.csv

  # One self-contained HTML page: tables, plots, renders of sampled grasps.
  report:
    cmd: somo-data report
    deps:
      - artifacts/filter/card.json
      - artifacts/evaluate
      - artifacts/train
      - artifacts/train_noprior
      - artifacts/hands.zarr
      - artifacts/objects.zarr
      - data/hands
      - pipeline/core
      - pipeline/geometry
      - pipeline/grasps
      - pipeline/hands
      - pipeline/objects
      - pipeline/physics
      - pipeline/report
      - pipeline/shape
      - pipeline/somo
      - pipeline/store
      - schemas
      - stages/common.py
      - stages/report.py
    params:
      - card.out
      - hands.store
      - hands.dir
      - objects.store
      - train.dir
      - evaluate.dir
      - design.dir
      - report
    outs:
      - artifacts/report/index.html
      - artifacts/report/renders.png

# `dvc plots show`: the curves of the files the stages write.
plots:
  - training loss per path:
      template: linear
      x: step
      y:
        artifacts/train/losses.tsv: [loss_gt, loss_prior]
  - success per hand (held-out objects):
      template: bar_horizontal
      x: success_rate
      y:
        artifacts/evaluate/success.csv: hand
  - guidance sweep:
      template: scatter
      x: guidance
      y:
        artifacts/evaluate/guidance.csv: success_rate

