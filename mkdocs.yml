# The documentation site: `pip install ".[docs]" && mkdocs build --strict` (CI builds it);
# `mkdocs serve` to read it locally. The pages are in docs/ (guides by task, results, the
# method, reliability, performance, development), the API reference from the docstrings (and
# the binding's _core.pyi), the notebooks and the changelog.
site_name: ilqg_rs
site_description: Learn high-precision robot positioning without a geometric model
docs_dir: docs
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
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [python]
          options:
            docstring_style: google
            # The docstrings name types in their prose (shapes, units), not in the Google fields.
            docstring_options:
              warn_missing_types: false
              warn_unknown_params: false
            show_source: false
            show_root_heading: true
            members_order: source
            filters: ["!^_"]
  - mkdocs-jupyter:
      # Executed at the build, so that their pages show the outputs (the notebooks are stored
      # without them); ILQG_RS_QUICK=1 runs their reduced sizes (CI does).
      execute: true
      allow_errors: false
      include: ["notebooks/*.ipynb"]
nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Guides:
      - Your own environment: guides/environments.md
      - Gymnasium: guides/gymnasium.md
      - Learning through torques: guides/torques.md
      - Parameter studies: guides/studies.md
      - Real-world conditions: guides/real-world.md
      - The real arm: guides/real-arm.md
      - Testing with pytest: guides/pytest.md
  - Results: results.md
  - The method as built: method.md
  - Reliability: reliability.md
  - Performance: performance.md
  - Development: development.md
  - API reference:
      - ilqg_rs: api/ilqg_rs.md
      - Environments: api/envs.md
      - Studies and tables: api/study.md
      - Plots and baselines: api/plot.md
      - The real arm: api/arm.md
      - pytest fixtures: api/pytest_plugin.md
  - Notebooks:
      - Quick start: notebooks/quickstart.ipynb
      - The paper's Table I: notebooks/parameter_study.ipynb
  - Changelog: changelog.md
