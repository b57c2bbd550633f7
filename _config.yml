# Jupyter Book 1.x. The book's root is the repository's root; `make book` (python -m dimreturn.book)
# executes every notebook with papermill, stages the sources in _build/book/<budget>/ and builds
# there with execution off, so a notebook is never executed by Sphinx.
title: "Diminishing Return of Value Expansion Methods: the companion book"
author: dimreturn
copyright: "2024"
only_build_toc_files: true
exclude_patterns: [.venv, ".venv-*", results, _build, tests, benchmarks, src, .ci, .hypothesis, "**.ipynb_checkpoints", README.md]

execute:
  execute_notebooks: "off"   # papermill has executed them already; errors there stop the build
  allow_errors: false
  stderr_output: show

parse:
  myst_enable_extensions: [amsmath, dollarmath, colon_fence, deflist]

html:
  use_repository_button: false
  use_issues_button: false
  home_page_in_navbar: true

sphinx:
  config:
    html_show_copyright: false
    html_last_updated_fmt: null
    nb_merge_streams: true
    myst_heading_anchors: 3
