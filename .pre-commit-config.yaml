# Local hooks only (the ruff of the dev extra): they run offline, here and in .ci/run.
repos:
  - repo: local
    hooks:
      - id: ruff
        name: ruff (lint and import order)
        entry: ruff check --fix
        language: system
        types: [python]
