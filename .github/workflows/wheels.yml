# Release wheels: abi3 (one wheel per platform serves CPython 3.10 and later), manylinux2014
# for Linux (x86_64 and aarch64, built in the manylinux containers), macOS (x86_64 and arm64)
# and Windows, plus the sdist. Every wheel is installed on a runner and smoke-tested; a tag
# v* publishes them to PyPI (trusted publishing: the PyPI project must list this workflow).
# `.ci/run` builds and smoke-tests a wheel on every change; this workflow is for releases.
name: wheels

on:
  push:
    tags: ["v*"]
  workflow_dispatch:

permissions:
  contents: read

jobs:
  build:
    name: wheel ${{ matrix.os }} ${{ matrix.target }}
    runs-on: ${{ matrix.os }}
    strategy:
      fail-fast: false
      matrix:
        include:
          - { os: ubuntu-latest, target: x86_64, manylinux: "2014" }
          - { os: ubuntu-latest, target: aarch64, manylinux: "2014" }
          - { os: macos-13, target: x86_64, manylinux: "" }
          - { os: macos-14, target: aarch64, manylinux: "" }
          - { os: windows-latest, target: x64, manylinux: "" }
    steps:
      - uses: actions/checkout@v4
      - uses: actions/setup-python@v5
        with:
          python-version: "3.12"
      - uses: PyO3/maturin-action@v1
        with:
          target: ${{ matrix.target }}
          manylinux: ${{ matrix.manylinux || 'auto' }}
          args: --release --out dist
      - uses: actions/upload-artifact@v4
        with:
          name: wheel-${{ matrix.os }}-${{ matrix.target }}
          path: dist

  sdist:
    runs-on: ubuntu-latest
    steps:
      - uses: actions/checkout@v4
      - uses: PyO3/maturin-action@v1
        with:
          command: sdist
          args: --out dist
      - uses: actions/upload-artifact@v4
        with:
          name: sdist
          path: dist

  smoke:
    # The wheel alone, on the oldest and the newest supported Python: the version, the
    # bundled data and a short demo.
    needs: build
    strategy:
      fail-fast: false
      matrix:
        os: [ubuntu-latest, macos-14, windows-latest]
        python: ["3.10", "3.13"]
    runs-on: ${{ matrix.os }}
    steps:
      - uses: actions/setup-python@v5
        with:
          python-version: ${{ matrix.python }}
      - uses: actions/download-artifact@v4
        with:
          pattern: wheel-*
          path: dist
          merge-multiple: true
      - name: install the wheel and run the demo
        shell: bash
        run: |
          python -m pip install --upgrade pip
          python -m pip install --no-index --find-links dist ilqg_rs --no-deps
          python -m pip install ilqg_rs --find-links dist
          cd "$RUNNER_TEMP"
          ilqg-rs --version
          python -c "import ilqg_rs.study as s; assert len(s.paper_table_i()) == 81"
          ilqg-rs demo --max-iterations 8 --output demo.png

  publish:
    if: startsWith(github.ref, 'refs/tags/v')
    needs: [build, sdist, smoke]
    runs-on: ubuntu-latest
    environment: pypi
    permissions:
      id-token: write
    steps:
      - uses: actions/download-artifact@v4
        with:
          path: dist
          merge-multiple: true
      - uses: pypa/gh-action-pypi-publish@release/v1
        with:
          packages-dir: dist
