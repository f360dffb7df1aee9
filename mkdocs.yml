site_name: diffuse-fsi
site_description: Fully Eulerian diffuse-interface fluid–structure interaction on DOLFINx
docs_dir: docs

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - toc.follow

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Writing a case: cases.md
  - Outputs: outputs.md
  - Parallel runs: parallel.md
  - Restarts and long runs: restart.md
  - Theory:
      - The diffuse-interface model: theory/model.md
      - The scheme (Algorithm 1): theory/scheme.md
      - Weak forms: theory/weak-forms.md
      - Departures from the paper: theory/departures.md
      - Stabilisation: theory/stabilisation.md
      - Remeshing: theory/remeshing.md
  - Validation:
      - "Example 1: manufactured solutions": validation/example1.md
      - "Example 2: the falling ball": validation/example2.md
      - Lid-driven cavity: validation/cavity.md
  - Performance: performance.md
  - Architecture: architecture.md
  - Python API: api.md

# every broken link or anchor is an error under --strict
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [src]
          options:
            docstring_style: google
            show_source: false
            show_root_heading: true
            show_submodules: false
            members_order: source
            heading_level: 2
            merge_init_into_class: true

markdown_extensions:
  - admonition
  - attr_list
  - md_in_html
  - tables
  - footnotes
  - toc:
      permalink: true
  - pymdownx.arithmatex:
      generic: true
  - pymdownx.superfences
  - pymdownx.details

# MathJax is loaded by the reader's browser; the build itself needs no network
extra_javascript:
  - javascripts/mathjax.js
  - https://cdn.jsdelivr.net/npm/mathjax@3/es5/tex-mml-chtml.js
