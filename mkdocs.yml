site_name: somo-data
site_description: Datasets of dexterous grasps for many robot hands, and the SOMO morphology-prior diffusion model trained on them.
docs_dir: docs
site_dir: site
exclude_docs: |
  gen_cli.py
theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight
markdown_extensions:
  - admonition
  - attr_list
  - footnotes
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
validation:
  nav:
    omitted_files: warn
    not_found: warn
  links:
    not_found: warn
    anchors: warn
    unrecognized_links: warn
nav:
  - Overview: index.md
  - Getting started: getting-started.md
  - Data:
      - Hands and URDFs: hands.md
      - Objects: objects.md
      - Grasp files (import / export): grasp-files.md
  - Making grasps:
      - Grasp synthesis: synthesis.md
      - The stability filter: stability.md
  - The model:
      - Shape encoder and embeddings: encoder.md
      - The SOMO model: model.md
      - Inverse kinematics: ik.md
      - Hand-design study: design.md
  - Results:
      - Evaluation and report: evaluation.md
      - Results: results.md
      - Benchmarks: benchmarks.md
  - Reference:
      - Command line: cli.md
      - Artifacts and schemas: artifacts.md
      - Code layout: layout.md
