# The checks of `make lint` and .ci/run, as git hooks: `pre-commit install` once (README, "Development").
# Local hooks from the project venv (`make setup` first), so the hooks use the tested ruff and mypy versions.
repos:
  - repo: local
    hooks:
      - id: ruff-check
        name: ruff check .
        entry: .venv/bin/ruff check .
        language: system
        types: [python]
        pass_filenames: false
      - id: ruff-format
        name: ruff format --check .
        entry: .venv/bin/ruff format --check .
        language: system
        types: [python]
        pass_filenames: false
      - id: mypy
        name: mypy on protocol/, pipelines/ and server/
        entry: .ci/mypy
        language: system
        types: [python]
        pass_filenames: false
