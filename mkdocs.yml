site_name: torchrl_edas
site_description: EDAS (Equivariant Data Augmentation from State inputs) for offline goal-conditioned RL, as TorchRL replay-buffer transforms
repo_name: torchrl_edas
docs_dir: docs
strict: true
exclude_docs: |
  _hooks/
hooks:
  - docs/_hooks/sphinx_markup.py

theme:
  name: material
  features:
    - navigation.sections
    - navigation.indexes
    - content.code.copy
  palette:
    - scheme: default

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Concepts: concepts.md
  - Beyond translations: beyond-translations.md
  - "Tutorial: augment your own replay buffer": tutorial.md
  - How-to:
      - Use with IQL, CQL, TD3+BC: how-to/offline-losses.md
      - Hindsight relabelling: how-to/hindsight-relabelling.md
      - Per-trajectory offsets with SliceSampler: how-to/per-trajectory-offsets.md
      - A custom dynamics model: how-to/custom-dynamics-model.md
      - Save and load bounds: how-to/save-load-bounds.md
      - Certified bounds and per-sample validity: how-to/certify-and-validity.md
      - TorchRL dataset classes (Minari, D4RL): how-to/torchrl-datasets.md
      - Standardized inputs for any TorchRL network: how-to/standardize-inputs.md
      - Sweeps on Ray, aggregates with rliable: how-to/sweeps.md
      - Offline to online (OfflineToOnlineReplayBuffer, Collector): how-to/offline-to-online.md
      - Datasets larger than memory: how-to/larger-than-memory.md
  - Results: results.md
  - Reliability: reliability.md
  - Design notes:
      - The library: design-notes.md
      - The lab, sweeps, performance: design-notes-lab.md
  - API reference:
      - api/index.md
      - Library:
          - TranslationBounds, uniform_offsets: api/bounds.md
          - DynamicsModel: api/dynamics.md
          - BoundLearner, symmetry_report: api/learner.md
          - certify_bounds, Certificate: api/certify.md
          - ValidityCheck, equivariance_errors: api/validity.md
          - EquivariantAugment, augment: api/augment.md
          - Mirror, MirrorAugment: api/mirror.md
          - discover_mirrors, MirrorReport: api/symmetry_search.md
          - HindsightRelabel: api/relabel.md
          - Networks: api/networks.md
          - CRRLoss: api/objectives.md
          - Save, reload, export a policy: api/checkpoint.md
          - Data and utils: api/data.md
      - Lab (torchrl_edas.experiments):
          - Tasks and datasets: api/tasks.md
          - Evaluation: api/evaluation.md
          - Training: api/training.md
          - Config and stages: api/config.md
          - Pipeline and ExampleRun: api/pipeline.md
          - Results: api/results.md
          - Plots: api/plots.md
          - Sweeps and aggregates: api/sweep.md

markdown_extensions:
  - admonition
  - attr_list
  - md_in_html
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.arithmatex:
      generic: true

extra_javascript:
  - javascripts/mathjax.js
  - https://unpkg.com/mathjax@3/es5/tex-mml-chtml.js

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: ["."]
          options:
            docstring_style: google
            docstring_options:
              # Several docstrings document related arguments together ("kp, kd: ...");
              # griffe cannot match such a row to one annotated parameter.
              warn_missing_types: false
            show_source: false
            show_root_heading: true
            show_root_full_path: false
            members_order: source
            heading_level: 2
            merge_init_into_class: true
            show_signature_annotations: true
            separate_signature: true
            filters: ["!^_"]
