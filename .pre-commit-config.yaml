# pre-commit (https://pre-commit.com): `pip install pre-commit && pre-commit install`.
# Local hooks run the tools pinned in pyproject's dev extra from the project's venv
# (`make` creates it), so a hook checks exactly what `make test` checks.
repos:
  - repo: local
    hooks:
      - id: ruff
        name: ruff check
        entry: .venv/bin/ruff check --force-exclude
        language: system
        types: [python]
      - id: mypy
        name: mypy (shipped packages)
        entry: .venv/bin/mypy
        language: system
        types: [python]
        pass_filenames: false
      - id: test-fast
        name: pytest -m "not slow"
        entry: .venv/bin/python -m pytest -q -m "not slow" -x
        language: system
        pass_filenames: false
        stages: [pre-push]
