# The docs site: `make docs` (mkdocs build --strict: every warning is an error).
site_name: shrl-jax
site_description: >-
  Safe hierarchical RL (safe-HIRO) on MuJoCo MJX versions of Bullet-Safety-Gym tasks,
  end to end in JAX
docs_dir: docs
strict: true

theme:
  name: material
  font: false            # no web fonts fetched by the pages
  features:
    - navigation.sections
    - navigation.top
    - navigation.indexes
    - content.code.copy
    - search.highlight

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences
  # README.md's quick start and layout, and BENCHMARKS.md's tables, are included by their
  # sections (`--8<-- [start:name]` comments there), so each text has one home.
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: ["."]
          options:
            # The docstrings are plain prose, not Google / NumPy sections.
            docstring_style: null
            # griffe reads the source only: nothing (jax, mujoco) is imported.
            allow_inspection: false
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            show_submodules: false
            members_order: source
            heading_level: 2
            show_signature_annotations: true

validation:
  nav:
    omitted_files: warn
    not_found: warn
    absolute_links: warn
  links:
    not_found: warn
    anchors: warn
    absolute_links: warn
    unrecognized_links: warn

nav:
  - Home: index.md
  - Using it:
      - Training, evaluating, sweeping: running.md
      - Faults: faults.md
      - Gymnasium: gymnasium.md
      - More than one machine: cluster.md
  - The tasks:
      - Environments: environments.md
      - Fidelity: fidelity.md
  - The method:
      - Safety layer and cost models: safety-layer.md
      - Results: results.md
  - Speed:
      - Speed: speed.md
      - Benchmarks: benchmarks.md
      - Hangs: hangs.md
      - Benchmark history (archive): archive/benchmarks-history.md
  - Extending: extending.md
  - API reference:
      - api/index.md
      - envs_mjx: api/envs_mjx.md
      - The safety layer: api/safety.md
      - Algorithms: api/algos.md
      - Trainer and runner: api/trainer.md
      - Commands (experiments): api/experiments.md
