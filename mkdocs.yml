site_name: casadical
site_description: Robot kinematic calibration with CasADi — the separable method of Ives (1995), variable projection, IPOPT and friends
docs_dir: docs
site_dir: site
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight
hooks:
  - docs/hooks/casadical_docs.py
plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: numpy
            show_source: false
            show_root_heading: true
            show_root_full_path: false
            members_order: source
            filters: ["!^_"]
            show_if_no_docstring: false
            heading_level: 2
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.arithmatex:
      generic: true
  - pymdownx.superfences
  - pymdownx.details
extra_javascript:
  - javascripts/mathjax.js
  - https://cdn.jsdelivr.net/npm/mathjax@3/es5/tex-mml-chtml.js
not_in_nav: |
  hooks/*
nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Tutorials:
      - The thesis PUMA 560: tutorials/thesis-puma.md
      - From a URDF to a calibrated URDF: tutorials/urdf.md
      - Full pose with σ and a robust loss: tutorials/full-pose.md
      - A fleet on Dask: tutorials/fleet.md
      - Compensation of an offline program: tutorials/compensation.md
      - "Measurement setups: targets, sockets, planes, priors": tutorials/setups.md
  - Guides:
      - "Calibrating: commands, outputs, options": guide/calibrate.md
      - URDF and DH in and out: guide/urdf-dh.md
      - Compensation: guide/compensation.md
      - Orientation data, weights and gross errors: guide/orientation.md
      - Several targets per pose: setups/targets.md
      - "Without an instrument: sockets, distances, planes": setups/contacts.md
      - Priors toward nominal: setups/priors.md
      - Many robots, and clusters: guide/fleets.md
      - Python and C: guide/python-and-c.md
      - Reproducibility: guide/reproducibility.md
  - How-to:
      - My data are in metres: howto/units.md
      - My fit reports underdetermined: howto/underdetermined.md
      - Which parameters should I fix?: howto/fixing.md
      - Which method should I use?: howto/methods.md
      - How many poses do I need?: howto/poses.md
      - How do I read the figures?: howto/figures.md
  - Explanation:
      - The separable method: explanation/separable.md
      - Variable projection and J_p: explanation/varpro.md
      - Scaling and conditioning: explanation/scaling.md
      - Identifiability: explanation/identifiability.md
      - The thesis's claims, checked: explanation/claims.md
      - Architecture: explanation/architecture.md
  - Reference:
      - Command line: reference/cli.md
      - Python API: reference/api.md
      - Model file: reference/model-file.md
      - Input files and units: reference/inputs.md
      - Output files: reference/outputs.md
