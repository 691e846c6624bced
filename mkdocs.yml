site_name: occtoolbox
site_description: Stochastic optimal feedback control with Markov chain approximations
docs_dir: docs
theme:
  name: material
nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Examples: examples/index.md
  - Problem files: problem-files.md
  - Method: method.md
  - Switching: switching.md
  - Validation: validation.md
  - Performance: performance.md
  - Command line: cli.md
  - API reference: reference/api.md
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          options:
            docstring_style: numpy
            show_source: false
markdown_extensions:
  - tables
  - toc:
      permalink: true
