# The same checks as CI (.ci/run), run locally on `git commit`:
#   .venv/bin/pip install pre-commit && .venv/bin/pre-commit install
# Local hooks run the project's own pinned tools from the virtualenv (make install).
repos:
  - repo: local
    hooks:
      - id: ruff-check
        name: ruff check
        entry: .venv/bin/ruff check
        language: system
        types: [python]
      - id: ruff-format
        name: ruff format --check
        entry: .venv/bin/ruff format --check
        language: system
        types: [python]
      - id: mypy
        name: mypy (strict; service, clients, bench, tests)
        entry: .venv/bin/mypy
        language: system
        pass_filenames: false
        types: [python]
