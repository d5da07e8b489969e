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
  # Each chapter runs in a fresh kernel in a temporary folder, outside the repository, as the
  # notebook a reader downloads (book/_ext/notebooks.py) runs wherever it is saved.
  run_in_temp: true

html:
  favicon: _static/favicon.png
  use_repository_button: false
  use_issues_button: false
  use_edit_page_button: false
  use_multitoc_numbering: false

# The course's repository: empty, the book names none, and a downloaded chapter's first cell
# says how to install rlcourse from a clone. With a URL (and the branch to install from), that
# cell says `%pip install "rlcourse @ git+URL@BRANCH"`, and the launch buttons below can work.
repository:
  url: ""
  path_to_book: book
  branch: main

launch_buttons:
  # A launch button appears on every chapter when repository.url and its service's URL are set:
  # binderhub_url (e.g. a BinderHub's), colab_url, jupyterhub_url. They are plain links, nothing
  # loads from the internet; Thebe (live code in the page) would, so it stays off.
  notebook_interface: jupyterlab
  binderhub_url: ""
  colab_url: ""
  jupyterhub_url: ""
  thebe: false

# The bibliography (sphinxcontrib-bibtex, which Jupyter Book 1 ships): book/references.bib, cited
# as {cite:t}`key` ("Sutton and Barto (2018)") or {cite:p}`key`, listed on the page references.md.
bibtex_bibfiles:
  - references.bib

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
    # Every chapter's download button offers the executed notebook, with an install cell first.
    notebooks: _ext
    # Declares three of Jupyter Book's own extensions safe for parallel reading (book/build.py).
    parallel_read: _ext
  # Merge the theme options below into those Jupyter Book makes from `repository` and
  # `launch_buttons` (the default, replacing them, would drop both).
  recursive_update: true
  config:
    bibtex_reference_style: author_year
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
