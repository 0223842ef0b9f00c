# The same checks as `make lint`, run by pre-commit before each commit (`pre-commit install`).
# Local hooks on the project's own virtual environment (`make setup`): the pinned ruff and mypy
# that CI uses, and nothing fetched from elsewhere.
repos:
  - repo: local
    hooks:
      - id: ruff-format
        name: ruff format (check)
        entry: .venv/bin/ruff format --check
        language: system
        types: [python]
      - id: ruff-check
        name: ruff check
        entry: .venv/bin/ruff check
        language: system
        types: [python]
      - id: mypy
        name: mypy (the whole tree, as make lint)
        entry: make -s typecheck
        language: system
        pass_filenames: false
        types: [python]
