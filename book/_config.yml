# Jupyter Book 1.x configuration. The book builds and renders fully offline.
title: "rlcourse: reinforcement learning you can run"
author: the rlcourse team
copyright: "2026"
only_build_toc_files: true

execute:
  # Every chapter is executed at build time and cached (jupyter-cache) for rebuilds.
  execute_notebooks: cache
  timeout: 600          # per cell; chapters are sized to run in tens of seconds
  allow_errors: false
  stderr_output: show

html:
  favicon: _static/favicon.png
  use_repository_button: false
  use_issues_button: false
  use_edit_page_button: false
  use_multitoc_numbering: false

launch_buttons:
  # No Binder/Colab/Thebe: those load scripts from the internet, and the book must work offline.
  notebook_interface: classic
  binderhub_url: ""
  colab_url: ""
  thebe: false

parse:
  myst_enable_extensions:
    - amsmath
    - dollarmath
    - colon_fence
    - deflist
    - substitution

sphinx:
  extra_extensions:
    # Serves MathJax 3 from _static/mathjax instead of a CDN.
    - sphinx-mathjax-offline
  local_extensions:
    # Drops sphinx-thebe's scripts (live code via Binder, not used offline).
    offline_book: _ext
  config:
    nb_execution_raise_on_error: true
    nb_execution_show_tb: true
    nb_merge_streams: true
    html_show_copyright: false
    # Keep the pydata theme from fetching anything or logging about the colour mode.
    # The pydata theme reads the colour mode from here; without it, it logs a console error.
    html_context:
      default_mode: light
    html_theme_options:
      navigation_with_keys: false
      use_download_button: true
      use_fullscreen_button: false
      show_toc_level: 2
    suppress_warnings: ["mystnb.unknown_mime_type"]
