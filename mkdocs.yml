site_name: motorsim-ppl
site_description: Motor simulation via coupled internal models -- declared DBNs compiled to vectorised SMC, with exact engines to compare
repo_url: https://github.com/motorsim/motorsim-ppl
strict: true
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
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: ["."]
          options:
            docstring_style: numpy
            show_source: false
            show_root_heading: true
            heading_level: 2
            merge_init_into_class: true
nav:
  - Home: index.md
  - Guides:
      - A custom proposal: guides/proposal.md
      - A Pyro guide: guides/pyro_guide.md
      - A novelty detector: guides/novelty.md
      - A new layer: guides/layer.md
      - A custom CPD family: guides/cpd_family.md
      - A new exact engine: guides/exact_engine.md
  - Topics:
      - Exact engines: exact.md
      - Layers and hierarchies: layers.md
      - Novelty detection: novelty.md
      - Diagnostics and smoothing: diagnostics.md
      - SQMC: sqmc.md
      - Learning: learning.md
      - Recordings: recordings.md
  - Reproduction report: reproduction.md
  - Benchmarks: benchmarks.md
  - API reference:
      - Declaring a DBN: api/graph.md
      - Compiling and running: api/compile.md
      - Inference engines: api/inference.md
      - Diagnostics and smoothing: api/diagnostics.md
      - Experiments: api/experiments.md
