site_name: rewardrisk
site_description: Risk-averse reinforcement learning with reward-based coherent risk measures, in JAX
docs_dir: docs
site_dir: site
strict: true
theme:
  name: material
  features: [navigation.sections, content.code.copy]
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
hooks:
  - docs/hooks.py
exclude_docs: |
  hooks.py
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [src]
          options:
            docstring_style: google
            # our Args name several parameters on one line ("lam, alpha, beta: ...") and rely on the
            # signature's annotations: neither is a mistake
            docstring_options: {warn_unknown_params: false, warn_missing_types: false}
            show_source: false
            show_root_heading: true
            heading_level: 2
            members_order: source
            filters: ["!^_"]
nav:
  - Home: index.md
  - API reference:
      - Measures: api/measures.md
      - Objectives: api/objectives.md
      - Environments: api/envs.md
      - Agent: api/agent.md
      - Training: api/training.md
      - Evaluation: api/evaluation.md
      - Compute: api/compute.md
      - Pictures: api/pictures.md
      - rewardrisk.sb3: api/sb3.md
      - Command line: api/cli.md
  - The mathematics: math.md
  - Benchmarks: benchmarks.md
  - Figures: figures.md
  - Grid-worlds: grids.md
  - Ray clusters: cluster.md
  - Extending: extending.md
  - Acceptance: acceptance.md
  - Mutation testing: mutation.md
