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
  workers: 0                   # processes, one object each at a time (convex decomposition is single-threaded); 0 = every core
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
    max_input_faces: 20000     # denser meshes (scans) are simplified before decomposition (CoACD: minutes otherwise)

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

augment:
  out: artifacts/augment/grasps.parquet    # synthesised grasps (input of `filter`)
  per_object: 16               # grasps per (hand, object) from scratch (default data: 4 hands x 22 objects = 1,408); grow adds more
  copies: 4                    # --from: perturbed copies per stable seed grasp
  objects: all                 # all | training: every object but the evaluation objects (train.eval_objects / train.split_file)
  device: auto                 # auto (CUDA when present) | cpu | cuda
  workers: 0                   # processes (one pair each at a time); 0 = every core; CUDA: 1
  executor: local              # local (worker processes) | ray (Ray tasks, one per pair: pip install -e ".[ray]"; --address); same output either way
  synthesis: {}                # overrides of pipeline/synthesis/optimize.py SynthesisConfig (energy weights, steps, init)

filter:
  input: artifacts/augment/grasps.parquet   # grasps to test (the augment stage's output)
  out: artifacts/filter/grasps.parquet      # every input row + the filter columns (`stable`)
  cache: .cache/physics        # simulator URDFs / convex-hull OBJ files by content (survives reruns)
  workers: 0                   # worker processes, one pybullet world each; 0 = every core
  executor: local              # local (worker processes) | ray (Ray tasks, one per work unit: pip install -e ".[ray]"; --address); same output either way
  chunk: 32                    # grasps per work unit (one (hand, object) pair; unit of resume)
  dataset_mode: true           # also require drift <= max_drift (D(R,O)'s CMapDataset_filtered rule)
  hull_vertices: 64            # cap on the vertices of each convex collision piece (speed)
  simulator: pybullet          # pybullet | mujoco: the engine of the stability test (same protocol; motor/contact models differ)
  protocol:                    # pipeline/physics/stability.py Protocol; D(R,O) values where physical
    dt: 0.01                   # s per control step (D(R,O): 1/100 s)
    substeps: 2                # physics substeps per step (D(R,O): 2)
    solver_iterations: 10      # constraint-solver iterations per substep
    friction: 3.0              # combined lateral friction at a hand-object contact (D(R,O): 3.0; each body gets sqrt)
    grasp_time: 1.0            # s, closing phase (D(R,O): 100 steps)
    push_time: 1.0             # s per push, 6 pushes +x +y +z -x -y -z (D(R,O): 100 steps each)
    push_scale: 0.5            # push force = push_scale x object mass, N (D(R,O): 0.5)
    open_fraction: 0.25        # start opened 25 % of the way to the opening limit (D(R,O))
    squeeze_fraction: 0.15     # target 15 % of the way to the closing limit (D(R,O))
    ramp: 0.5                  # s over which the joint targets move from start to target
    closing_min_cos: 0.2       # joints whose motion is this tangential to the object are held
    max_torque: 1.0            # N m, revolute motor limit
    max_force: 20.0            # N, prismatic motor limit
    position_gain: 0.1         # pybullet POSITION_CONTROL gains (0.3 lets a 20 N jaw push through a box)
    velocity_gain: 1.0
    joint_damping: 0.0         # pybullet jointDamping is explicit: 0.05 made the generated hands oscillate at 80 rad/s
    object_damping: 0.0        # object linear/angular damping (free body, gravity off)
    max_displacement: 0.02     # m, stable if |end - start| <= this (D(R,O): 2 cm)
    max_drift: 0.05            # m, dataset mode: |end - initial| <= this (D(R,O): 5 cm)
    max_penetration: 0.005     # m, a grasp starting deeper inside the object is never stable (D(R,O)'s depth check: 5 mm)

grow:                          # MultiDex-style growth (stages/augment.py grow): stable grasps → perturbed, re-optimised copies
  seeds: artifacts/filter/grasps.parquet   # its stable rows are the seeds
  copies: 2                    # copies per seed at least (augment.synthesis.seed_* set the perturbation and schedule)
  target_per_hand: 400         # a hand with fewer stable seeds gets more copies: ceil((target - seeds) / (seeds * expected_yield)) ...
  expected_yield: 0.5          # ... the share of grown grasps assumed stable ...
  max_copies: 16               # ... at most this many per seed (0 target: every hand `copies`)
  out: artifacts/grow/grasps.parquet       # tested by the filter-grow stage → artifacts/filter_grow/grasps.parquet

card:                          # the dataset card (stages/card.py)
  inputs:                      # the dataset's filter outputs, each grasp counted once
    - artifacts/filter/grasps.parquet
    - artifacts/filter_grow/grasps.parquet
  out: artifacts/filter/card.json

encoder:                       # the frozen shape encoder (TripoSG VAE architecture), pretrained locally
  preset: tiny                 # tiny | small | triposg (the released architecture, 28.5 M encoder parameters)
  overrides: {}                # EncoderConfig fields replacing the preset's (pipeline/shape/encoder.py)
  checkpoint: artifacts/encoder/encoder.safetensors   # `encoder pretrain` output; its report: encoder.json
  cache: .cache/encoder_corpus # corpus shapes (surface samples + SDF labels) by mesh content (survives reruns)
  device: auto                 # auto (CUDA when present) | cpu | cuda
  holdout: 0.1                 # fraction of the corpus held out for the reconstruction report
  corpus:                      # pipeline/shape/corpus.py CorpusConfig: pybullet_data + generated shapes only
    n_random_objects: 300      # pybullet_data/random_urdfs objects (of 1000)
    n_generated_hands: 12      # random generated hands whose links join the corpus
    n_object_variants: 2       # random anisotropic variants of each generated default object
    n_surface: 4096            # surface points (+ normals) per shape
    n_queries: 8192            # SDF-labelled query points per shape
  pretrain:                    # pipeline/shape/pretraining.py PretrainConfig (other fields: their defaults)
    steps: 800
    batch: 8
    lr: 1.0e-3
    queries: 1024              # SDF queries per shape per step
    kl_weight: 1.0e-4
    init_logvar: -6.0          # a fresh model's posterior starts narrow (std 0.05)
    contrastive_weight: 0.1    # InfoNCE between the pooled tokens of two point subsets of a shape
    truncation: 0.1            # SDF clamp, unit-ball units

embed:
  dir: artifacts/embed         # hands/<hand>.zarr, objects/<object id>.zarr (schemas/embeddings.py)
  checkpoint: artifacts/encoder/encoder.safetensors   # or one written by `somo-data encoder load`
  link_tokens: 64              # M FPS queries per link cloud; the link token pools their latent means
  link_pool: mean              # mean | single (M = 1)
  object_points: 2048          # N points of the object cloud given to the encoder
  object_tokens: 64            # P patch tokens per object
  partial_views: 4             # one-side partial clouds per object (0 = none)
  partial_keep: 0.5            # fraction of the cloud each partial view keeps
  object_subsets: 8            # more seeded point subsets per object (training augmentation)
  device: auto                 # auto (CUDA when present) | cpu | cuda

train:                         # SOMO's denoiser (pipeline/somo/): GT path + morphology-prior path
  dir: artifacts/train         # model.safetensors (weights + configuration + input digests),
                               # losses.tsv (loss per step: dvc plots), metrics.json (dvc metrics)
  resume_dir: .cache/train     # resume states of runs in progress (a killed run continues)
  grasps:                      # the stable rows of these filter outputs are the GT path (each grasp once; [] = prior only)
    - artifacts/filter/grasps.parquet
    - artifacts/filter_grow/grasps.parquet
  split_file: ""               # {"train": [...], "validate": [...]} by object id; "" = eval_objects
  eval_objects:                # held out by shape: whole families the model (and the encoder's
    - somo+torus_4cm           # corpus) never see at any size; `train` refuses an evaluation
    - somo+torus_8cm           # object whose unit-ball shape is a near-duplicate of a training
    - somo+torus_12cm          # object's (pipeline/shape/similarity.py)
    - pybullet+duck
    - pybullet+mug
  annotation_free: [gen_four_finger]   # no GT grasp of these hands is used: prior path only
  prior_hands: null            # hands in the prior path (null = every hand of the store)
  init_from: ""                # a model checkpoint to fine-tune (e.g. after adding a hand)
  preset: cpu                  # cpu | paper (8 layers, d = 384; pipeline/somo/config.py)
  overrides: {}                # DenoiserConfig fields replacing the preset's
  device: auto                 # auto (CUDA when present) | cpu | cuda
  diffusion: {}                # DiffusionConfig overrides (default: 1000 linear β in [1e-4, 0.02], ε-prediction; schedule: cosine, prediction: v | sample)
  config:                      # pipeline/somo/config.py TrainConfig
    steps: 3000
    batch_size: 64
    prior_fraction: 0.5        # share of each batch from the prior path
    prior_weight: 1.0          # λ in L = L_GT + λ L_noGT
    p_uncond: 0.1              # condition dropout on GT examples
    lr: 1.0e-3                 # Adam (the paper: 1e-4 over 100k steps)
    lr_gamma: 0.8              # StepLR factor ...
    lr_step_size: 1000         # ... every 1000 steps (0: every lr_epochs GT epochs, the paper's
    lr_epochs: 20              #   rule — every 60 steps on the default data's ~80 GT grasps)
    grad_clip: 1.0
    lr_schedule: step          # step (the StepLR above) | cosine (lr → 0 over the steps after the warm-up)
    warmup_steps: 0            # linear warm-up steps (either schedule)
    min_snr_gamma: 0.0         # min-SNR-γ loss weights (Hang et al. 2023: 5); 0 = the paper's unweighted Eq. 6
    checkpoint_every: 250      # steps between resume states

sample:                        # grasps from the model (pipeline/somo/sampler.py)
  out: artifacts/sample/grasps.parquet
  checkpoint: artifacts/train/model.safetensors
  n: 16                        # grasps per (hand, evaluation object)
  partial_view: -1             # -1 = full object clouds; V = the embed stage's partial view V
  device: auto
  config:                      # SampleConfig
    steps: 100                 # DDIM steps (the paper's)
    eta: 1.0
    guidance: 1.25             # classifier-free guidance scale s (the paper's)
    batch_size: 256
    threads: 0                 # CPU: batches denoised this many at a time, a thread each (0 = cores)
  ik: {}                       # pipeline/hands/ik.py IKConfig overrides (64 LM iterations, ...)
  refine:                      # after IK, a short optimisation under augment's energy (beyond the paper)
    steps: 0                   # 0 = off (the paper's pipeline)

evaluate:                      # the paper's tables on the held-out objects (pipeline/evaluation/)
  dir: artifacts/evaluate      # pairs.parquet, grasps/<condition>.parquet, metrics.json, ...
  n: 8                         # grasps per hand × object × condition (the paper: 100)
  guidance: [0.75, 1.0, 1.25, 1.5, 2.0]   # the sweep (Table 3b); sample.config.guidance is the main one
  partial_view: 0              # one-side partial clouds: the embed stage's view 0 (-1 = none)
  noprior_checkpoint: artifacts/train_noprior/model.safetensors   # the ablation ("" = none)
  synthesis: true              # the non-learned baseline: augment's optimiser on the same pairs
  synthesis_steps: [25, 50, 100]   # ... also at these optimiser steps (the success-time curve)
  refine_steps: [10, 25, 50]   # the main condition's grasps refined by these steps (beyond the paper)
  workers: 0                   # simulation / synthesis processes; 0 = every core

report:                        # one self-contained HTML page (pipeline/report/)
  out: artifacts/report/index.html
  renders_per_hand: 2          # held-out objects rendered per hand (a success and a failure each)
  render_size: 240             # pixels

design:                        # the hand-design study (`somo-data design`, SOMO Appendix C; not a DVC
                               # stage): variants of one hand, trained through the prior path only by
                               # fine-tuning the current model, evaluated on the held-out objects
  dir: artifacts/design        # hands/<base>__<name>/ variant folders, hands.zarr, prior/, embed/,
                               # train/, evaluate/, table.csv, design.json (the project's stores are
                               # only read)
  base: data/hands/gen_four_finger   # the hand folder (any URDF folder) the variants are made from
  base_annotation_free: true   # the base hand in the prior path only too, like its variants
  variants:                    # name → edits: the `hands variant` options in snake case
    no_middle: {remove_finger: finger1_abduct_link}
    no_index: {remove_finger: finger0_abduct_link}
    short: {shorten_fingers: true}
    long: {lengthen_fingers: true}
    short_keep_thumb: {shorten_fingers: true, keep_thumb: true}
  init_from: artifacts/train/model.safetensors   # the model fine-tuned (the train stage's)
  steps: 1000                  # fine-tuning steps (the rest as train.config)
  n: 8                         # grasps per hand × held-out object
