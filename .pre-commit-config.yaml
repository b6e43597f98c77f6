# pre-commit install   (then every commit runs these; `pre-commit run --all-files` runs them on the tree)
repos:
  - repo: https://github.com/astral-sh/ruff-pre-commit
    rev: v0.17.7
    hooks:
      - id: ruff-check
      - id: ruff-format
  - repo: local
    hooks:
      # The public API, type-checked in the project's own environment (it needs torch and LeRobot);
      # the files and settings are [tool.mypy] in pyproject.toml.
      - id: mypy
        name: mypy (public API)
        entry: .venv/bin/python -m mypy
        language: system
        pass_filenames: false
        files: ^lerobot_lift/.*\.py$
