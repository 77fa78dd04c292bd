site_name: parrender
site_description: A parallel polygon renderer in Python after eqPly
docs_dir: docs
strict: true
theme:
  name: material
  font: false        # system fonts: the site loads nothing from other hosts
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
  - pymdownx.highlight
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
  - Home: index.md
  - Install: install.md
  - Commands:
      - Overview and inputs: commands.md
      - Command-line reference: cli.md
      - info: info.md
      - render: render.md
      - bench: bench.md
      - compare: compare.md
      - trade: trade.md
      - tune: tune.md
      - view: view.md
      - devices: devices.md
      - Statistics and verdicts: statistics.md
  - Configs and compounds:
      - Configs: configs.md
      - Decompositions: decompositions.md
      - Anti-aliasing: anti-aliasing.md
      - Level of detail: lod.md
      - Knob reference: knobs.md
  - Load balancing:
      - Load equalizer: load-balancing.md
      - Tile queue: tile-queue.md
      - Dynamic frame resolution: dfr.md
  - Beyond one machine:
      - MPI ranks: mpi.md
      - Compositing between ranks: mpi-compositing.md
  - Inside parrender:
      - Architecture: architecture.md
      - Extending: extending.md
      - "Reliability: files and the cache": reliability-files.md
      - "Reliability: bounded inputs": reliability-limits.md
      - Development: development.md
  - Measurements:
      - Measurements: measurements.md
      - Open scans: open-scans.md
