# The documentation site: `pip install -e '.[docs]' && mkdocs serve` (or `mkdocs build --strict`).
# tests/unit/test_docs.py builds it with --strict (every warning fails the suite).
site_name: mavguide
site_description: Offboard NMPC guidance for PX4 and ArduPilot multicopters over MAVLink
repo_name: mavguide
docs_dir: docs
strict: true
hooks:
  - docs/hooks.py

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight

exclude_docs: |
  hooks.py
  generate.py

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - On a real vehicle: real-vehicle.md
  - Concepts:
      - The model and the reference: concepts/model.md
      - The NMPC and its solvers: concepts/nmpc.md
      - h(x), the certificate, Theorem 4.3: concepts/stability.md
      - Algorithm 1 (horizon adaptation): concepts/algorithm1.md
      - Progress along the path: concepts/progress.md
      - Estimation and delay compensation: concepts/estimation.md
      - Frames: concepts/frames.md
  - The daemon: daemon.md
  - Plan it in your ground station: ground-station.md
  - The simulator: simulator.md
  - Identification: identification.md
  - Sweeps and tuning: sweeps.md
  - Results: results.md
  - Performance: performance.md
  - Architecture: architecture.md
  - Reference:
      - Configuration: configuration.md
      - Command line: cli.md
      - Benchmark notes: benchmarks.md
      - API, mavguide.control: api/control.md
      - API, mavguide.link: api/link.md

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.arithmatex:
      generic: true
  - pymdownx.superfences
  - pymdownx.details
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true

extra_javascript:
  - javascripts/mathjax.js
  - https://unpkg.com/mathjax@3/es5/tex-mml-chtml.js

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [".", "sim"]
          options:
            docstring_style: numpy
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            members_order: source
            filters: ["!^_"]
            heading_level: 2
            show_signature_annotations: true
            separate_signature: true

validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
