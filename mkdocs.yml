site_name: uavgbs
site_description: UAV routing under navigation drift with ground-based correction stations
docs_dir: docs
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
hooks:
  - docs/hooks.py
validation:
  nav:
    omitted_files: warn
  links:
    not_found: warn
    anchors: warn
    unrecognized_links: warn
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.highlight
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: sphinx
            show_source: false
            show_root_heading: true
            members_order: source
            heading_level: 2
nav:
  - Home: index.md
  - Commands: commands.md
  - The environment: env.md
  - Regional scale: scale.md
  - Solvers:
      - MILP: milp.md
      - Closed-loop optimum: adaptive.md
  - Training: training.md
  - Agents and evaluation: agents.md
  - Model card: pretrained.md
  - Leaderboard: benchmark.md
  - Reproducing the seed paper:
      - How: reproduce.md
      - The report: reproduction/report.md
  - Benchmark results: results.md
  - Errors and exit codes: errors.md
  - API reference: api.md
exclude_docs: |
  hooks.py
