# The documentation site: `pip install -e ".[docs]"`, then `mkdocs build --strict` (or `mkdocs
# serve`). tests/test_docs.py builds it strictly. Notebooks and the measurement history live
# outside docs/ and are mounted by docs/_hooks/mount.py; the notebooks are rendered, never run
# here (tests/test_notebooks.py runs them).
site_name: eco_jax
site_description: Batched, differentiable Endpoint-Constrained Optimization (ECO) of driving trajectories in JAX
docs_dir: docs
strict: true
exclude_docs: |
  /_hooks/
not_in_nav: |
  /bench/results/
watch:
  - eco_jax
  - notebooks
  - bench/RESULTS.md
  - bench/results
hooks:
  - docs/_hooks/mount.py
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy

markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.highlight

plugins:
  - search
  - mkdocs-jupyter:
      include: ["*.ipynb"]
      execute: false
      include_source: true
      cache: false
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            show_source: false
            show_root_heading: false
            show_root_toc_entry: false
            show_signature_annotations: true
            separate_signature: true
            members_order: source
            filters: ["!^_"]
            heading_level: 2
            show_if_no_docstring: false
            docstring_options:
              # eco_jax's docstrings document some parameters that have no annotation, and a
              # few as "a, b: ..." for two at once; neither is an error of the rendered page
              warn_missing_types: false
              warn_unknown_params: false

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - What ECO computes: objective.md
  - Where the published objective distorts plans: envelope.md
  - Against Autoware's QP smoother: peers.md
  - Command line: commands.md
  - Datasets:
      - Refining a recorded dataset: datasets.md
      - Dataset format: dataset_format.md
      - ECO inside your own Ray pipeline: ray.md
      - Emulated policy profiles: profiles.md
  - Simulators: simulators.md
  - PyTorch: torch.md
  - Studies, controller, gradients: studies.md
  - Learned policies: learned-policies.md
  - Solver: solver.md
  - Performance:
      - Current numbers: performance.md
      - Measurement history: bench/RESULTS.md
  - Reproducing the paper: reproduction.md
  - Notebooks:
      - Notebooks and figures: notebooks.md
      - Quickstart: notebooks/quickstart.ipynb
      - Where errors arise: notebooks/where_errors_arise.ipynb
      - Weight sweep: notebooks/weight_sweep.ipynb
      - Ablations: notebooks/ablations.ipynb
      - Closed loop: notebooks/closed_loop.ipynb
      - Learned policies: notebooks/learned_policies.ipynb
      - Validity envelope: notebooks/envelope.ipynb
      - Training a PyTorch planner through ECO: notebooks/torch_training.ipynb
  - Dependencies and upgrades: dependencies.md
  - Layout and tests: layout.md
  - API reference:
      - Overview: api/index.md
      - eco_jax: api/eco_jax.md
      - eco_jax.refine: api/refine.md
      - eco_jax.config, eco_jax.status: api/config.md
      - eco_jax.refiner: api/refiner.md
      - eco_jax.cost: api/cost.md
      - eco_jax.boundary: api/boundary.md
      - eco_jax.metrics: api/metrics.md
      - eco_jax.solvers: api/solvers.md
      - eco_jax.operators: api/operators.md
      - eco_jax.qp_smoother: api/qp_smoother.md
      - eco_jax.stream: api/stream.md
      - eco_jax.data.io: api/data.io.md
      - eco_jax.adapters: api/adapters.md
      - eco_jax.serve: api/serve.md
      - eco_jax.torch: api/torch.md
      - eco_jax.ray_refine: api/ray_refine.md
      - eco_jax.closed_loop: api/closed_loop.md
      - eco_jax.tune: api/tune.md
      - eco_jax.studies: api/studies.md
