site_name: sguide
site_description: Distributed actor-learner training of robot navigation policies with stochastic guidance (Xie et al.)
docs_dir: docs
site_dir: build/site
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
hooks:
  - docs/hooks/reference.py
exclude_docs: |
  hooks/
  bench/
validation:
  nav:
    omitted_files: warn
    not_found: warn
  links:
    not_found: warn
    anchors: warn
    absolute_links: warn
    unrecognized_links: warn
markdown_extensions:
  - admonition
  - attr_list
  - pymdownx.details
  - pymdownx.superfences
  - tables
  - toc:
      permalink: true
nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Training: training.md
  - Worlds: worlds.md
  - Watching a run: watching.md
  - The distributed stack: stack.md
  - Several machines: deploy.md
  - On a real robot: robot.md
  - Experiments and the paper: experiments.md
  - Results: results.md
  - Benchmarks: benchmarks.md
  - Architecture: architecture.md
  - Reference:
      - Configuration: reference/config.md
      - Command line: reference/cli.md
  - Lab logs:
      - Results log: lab/results.md
      - Benchmarks log: lab/benchmarks.md
      - Experiments log: lab/experiments.md
