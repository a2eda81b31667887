# pre-commit install; the same checks as .ci/run (ruff check, mypy, the import-linter layer contracts)
repos:
  - repo: https://github.com/astral-sh/ruff-pre-commit
    rev: v0.6.9
    hooks:
      - id: ruff
  - repo: local
    hooks:
      # mypy and lint-imports need the project's own environment (pip install -e ".[dev]")
      - id: mypy
        name: mypy
        entry: mypy
        language: system
        types: [python]
        pass_filenames: false
      - id: lint-imports
        name: lint-imports (layer contracts in pyproject.toml)
        entry: lint-imports
        language: system
        types: [python]
        pass_filenames: false
