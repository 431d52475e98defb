# The documentation site: `pip install -e ".[docs]"`, then `mkdocs build --strict` (into
# site/) or `mkdocs serve`.  Offline by construction: Material bundles its assets, no web
# font is loaded (theme.font: false), and the leaderboard page is generated from
# results/leaderboard.json at build time (docs/hooks/site.py), with the committed figures
# copied into the site; tests/test_site.py checks that no page requests another host.
site_name: pkm-track
site_description: Output-feedback control benchmark for a redundantly actuated planar parallel robot under bounded noise
repo_name: pkm-track
docs_dir: docs
site_dir: site
# board.html, not board/: the built site also opens from the file system (file://), all but
# the search, whose worker needs a server (`python -m http.server -d site`).  Material's
# offline plugin would make search work from file:// too, but loads a shim from a CDN.
use_directory_urls: false
not_in_nav: |
  /repo/**
# The hooks are code of the build, not pages.
exclude_docs: |
  /hooks/

theme:
  name: material
  font: false
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - toc.follow
  palette:
    - scheme: default
      primary: indigo
      toggle:
        icon: material/brightness-7
        name: dark mode
    - scheme: slate
      primary: indigo
      toggle:
        icon: material/brightness-4
        name: light mode

hooks:
  - docs/hooks/site.py

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            # The docstrings mix NumPy sections with free text: rendered as Markdown, unparsed.
            docstring_style: null
            show_source: false
            show_root_heading: true
            show_root_full_path: false
            members_order: source
            filters: ["!^_"]
            heading_level: 2
            merge_init_into_class: true
            show_signature_annotations: true
            separate_signature: true

markdown_extensions:
  - admonition
  - attr_list
  - md_in_html
  - tables
  - toc:
      permalink: true
  - pymdownx.details
  - pymdownx.superfences
  - pymdownx.highlight:
      use_pygments: true
  - pymdownx.inlinehilite
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true

extra_css:
  - assets/board.css
extra_javascript:
  - assets/board.js

validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - The environment:
      - The environment: environment.md
      - Pictures and videos: video.md
  - Policies and estimators: policies.md
  - Writing your own policy: own-policy.md
  - Leaderboard:
      - The board (interactive): board.md
      - Results and discussion: results.md
      - How the board works: leaderboard.md
  - Robustness:
      - Results: robustness-results.md
      - The study: robustness.md
  - Training (SB3, RL Zoo, sbx): training.md
  - Campaigns:
      - On Ray: ray.md
      - The campaign layer: campaigns.md
  - The model:
      - Model and equations: model.md
      - The compiled kernels: kernels.md
      - Kalman tuning: tuning.md
  - Commands:
      - Every command: commands.md
      - The CLI convention: cli.md
  - Benchmarks: benchmarks.md
  - Architecture: architecture.md
  - API:
      - Overview: api/index.md
      - pkm_env: api/pkm_env.md
      - controllers: api/controllers.md
      - experiments: api/experiments.md
  - Changelog: changelog.md
