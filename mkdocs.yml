site_name: qjax
site_description: Batched, differentiable robustness studies of adaptive quadrotor controllers in JAX
docs_dir: docs
site_dir: site
theme:
  name: material
nav:
  - Home: index.md
  - Guide: guide.md
  - Conventions: conventions.md
  - Controllers: controllers.md
  - Bring your own controller: byo-controller.md
  - Airframes: airframes.md
  - Requirements: requirements.md
  - Rare failures: reliability.md
  - Scenarios: scenarios.md
  - Scaling out: scaling.md
  - Performance: performance.md
  - Design: design.md
  - API: api.md
  - Changelog: changelog.md
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          options:
            show_source: false
            docstring_style: sphinx
