# The documentation site: `mkdocs build --strict` (.ci/run; pip install -e ".[docs]"), `mkdocs serve` to
# read it while editing. Its pages are README.md and docs/*.md at their paths in the repository
# (docs/hooks.py lays them out so), so their relative links work on the site as on GitHub; docs/api/ is
# the API reference, written by mkdocstrings from the docstrings.
site_name: td3
site_description: TD3 and TD7 for Gymnasium continuous control, in JAX
docs_dir: docs
hooks:
  - docs/hooks.py
theme:
  name: material
  font: false  # the system's fonts: the site fetches nothing from elsewhere
  features:
    - navigation.sections
    - content.code.copy
validation:  # each a warning, so an error under --strict
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
markdown_extensions:
  - tables
  - admonition
  - pymdownx.superfences
  - pymdownx.snippets:  # the tutorial's code, included from src/ by its `--8<-- [start:NAME]` markers
      base_path: ["."]
      check_paths: true  # a missing file or section fails the build
      dedent_subsections: true
  - toc:
      permalink: true
      slugify: !!python/object/apply:pymdownx.slugs.slugify {kwds: {case: lower}}  # GitHub's anchors
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [src]
          options:
            show_root_heading: true
            show_source: false
            members_order: source
            merge_init_into_class: true
            separate_signature: true
            show_signature_annotations: true
            filters: ["!^_"]
nav:
  - Home: README.md
  - Guides:
      - "Teach the ant to walk: TD3 in 15 steps": docs/tutorial.md
      - Which preset when: docs/presets.md
      - Using td3: docs/guide.md
      - TD7: docs/td7.md
      - Robot arms and HER: docs/her.md
      - The vectorized loop: docs/vector.md
      - Sweeps: docs/sweeps.md
      - Deploying a policy: docs/deploy.md
      - Checkpoints and resume: docs/checkpoints.md
      - Results: docs/results.md
      - Speed: docs/speed.md
      - Tests: docs/tests.md
      - The code: docs/layout.md
  - API reference:
      - Training: docs/api/training.md
      - Config and presets: docs/api/config.md
      - Trained policies: docs/api/policy.md
      - Evaluation: docs/api/evaluate.md
      - Export: docs/api/export.md
      - Comparing runs: docs/api/compare.md
      - Logging and model cards: docs/api/logging.md
      - Sweeps: docs/api/sweeps.md
      - Errors: docs/api/errors.md
