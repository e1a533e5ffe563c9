site_name: gsc-replay
site_description: >-
  Goal-oriented semantic communication research on robot-arm digital twins: record Franka episodes as ROS 2 MCAP
  logs, replay them through Feature Selection, a Nakagami-m channel and transmission policies into a Pinocchio
  twin, and compare.
docs_dir: docs
# `mkdocs build` writes here (build/ is ignored by git); CI and the tests pass their own `-d`.
site_dir: build/site
strict: true
use_directory_urls: false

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
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.details

# Every broken link or anchor is a warning, and strict mode makes a warning fail the build.
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

# The CLI reference's help texts are generated when the site is built (docs/hooks/cli_reference.py), and every
# decision record docs/decisions/NNNN-*.md is listed under "Design decisions" in id order (docs/hooks/decisions_nav.py).
hooks:
  - docs/hooks/cli_reference.py
  - docs/hooks/decisions_nav.py
exclude_docs: |
  hooks/

nav:
  - Home: index.md
  - Getting started:
      - Quickstart: quickstart.md
      - Your own bags: own-bags.md
      - Reading a result: reading-results.md
  - Reference:
      - CLI reference: cli.md
      - The log format: log-format.md
      - Robustness and exit codes: robustness.md
      - Layout and the environment step: layout.md
  - The pipeline:
      - The physical twin and the dataset: physical-twin.md
      - Replay: replay.md
      - PPDQN and the sweep: ppdqn.md
      - Baselines and conditions: baselines.md
      - Reports: reports.md
  - Evaluation:
      - The evaluation protocol: protocol.md
      - Results: results.md
      - Studies: studies.md
      - Benchmarks: benchmarks.md
  - Integrations:
      - Foxglove: foxglove.md
      - Gymnasium: gymnasium.md
      - Cluster (Ray): cluster.md
  - Design decisions:
      - decisions/index.md
      - Lab notebook (old entry names): notebook.md
