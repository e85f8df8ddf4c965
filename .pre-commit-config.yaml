# The lint gate on each commit: `pip install pre-commit && pre-commit install`.
# The same checks as `make lint` (and .ci/run), run in the current environment.
repos:
  - repo: local
    hooks:
      - id: rustfmt
        name: cargo fmt --check
        entry: cargo fmt --check
        language: system
        types: [rust]
        pass_filenames: false
      - id: clippy
        name: cargo clippy (with the binding, -D warnings)
        entry: cargo clippy --all-targets --features python -- -D warnings
        language: system
        types: [rust]
        pass_filenames: false
      - id: ruff-check
        name: ruff check
        entry: ruff check
        language: system
        types_or: [python, pyi]
      - id: ruff-format
        name: ruff format --check
        entry: ruff format --check
        language: system
        types_or: [python, pyi]
      - id: mypy
        name: mypy
        entry: python -m mypy
        language: system
        types_or: [python, pyi]
        pass_filenames: false
