# The release matrix: abi3 wheels (CPython >= 3.9) for Linux x86_64 and aarch64
# (manylinux2014), macOS x86_64 and arm64 and Windows x86_64, each tested by the full test suite
# from its own install, and the sdist, built from the sdist on a machine with Rust. A tag v*
# publishes them all to PyPI (trusted publishing).
name: release

on:
  push:
    tags: ["v*"]
  pull_request:
    paths: [".github/workflows/release.yml", "pyproject.toml", "Cargo.toml", "build.rs"]
  workflow_dispatch:

permissions:
  contents: read

jobs:
  wheel:
    name: wheel ${{ matrix.os }} ${{ matrix.target }}
    runs-on: ${{ matrix.runner }}
    strategy:
      fail-fast: false
      matrix:
        include:
          - { os: linux, runner: ubuntu-24.04, target: x86_64, manylinux: "2014" }
          # native arm runner: the wheel's tests run on the CPU it is built for
          - { os: linux, runner: ubuntu-24.04-arm, target: aarch64, manylinux: "2014" }
          - { os: macos, runner: macos-15-intel, target: x86_64, manylinux: "" }
          - { os: macos, runner: macos-15, target: aarch64, manylinux: "" }
          - { os: windows, runner: windows-2022, target: x64, manylinux: "" }
    steps:
      - uses: actions/checkout@v4
      - uses: actions/setup-python@v5
        with:
          python-version: "3.11"
      - name: build the wheel
        uses: PyO3/maturin-action@v1
        with:
          target: ${{ matrix.target }}
          manylinux: ${{ matrix.manylinux || 'auto' }}
          args: --release --out dist
          # into the manylinux container too, which may have no git checkout to ask
          docker-options: -e EHPY_COMMIT
        env:
          EHPY_COMMIT: ${{ github.sha }}  # for ehpy.build_info()
      - name: test suite against this wheel's install
        shell: bash
        run: |
          python -m venv wheel-venv
          if [ -x wheel-venv/Scripts/python.exe ]; then py=wheel-venv/Scripts/python.exe; else py=wheel-venv/bin/python; fi
          "$py" -m pip install --upgrade pip
          whl=$(ls dist/ehpy-*.whl)
          "$py" -m pip install --only-binary ehpy "$whl[test]"
          cd tests
          "../$py" -m ehpy --version
          "../$py" -m pytest -q -p no:cacheprovider --rootdir . .
      - uses: actions/upload-artifact@v4
        with:
          name: wheel-${{ matrix.os }}-${{ matrix.target }}
          path: dist/*.whl
          if-no-files-found: error

  sdist:
    name: sdist
    runs-on: ubuntu-24.04
    steps:
      - uses: actions/checkout@v4
      - uses: actions/setup-python@v5
        with:
          python-version: "3.11"
      - name: build the sdist
        uses: PyO3/maturin-action@v1
        with:
          command: sdist
          args: --out dist
      - name: install from the sdist (Rust present) and run a smoke test
        shell: bash
        run: |
          python -m venv sdist-venv
          sdist-venv/bin/python -m pip install --upgrade pip
          sdist-venv/bin/python -m pip install dist/ehpy-*.tar.gz
          cd "$RUNNER_TEMP"
          "$GITHUB_WORKSPACE/sdist-venv/bin/ehpy" --version
          "$GITHUB_WORKSPACE/sdist-venv/bin/ehpy" simulate paper
      - uses: actions/upload-artifact@v4
        with:
          name: sdist
          path: dist/*.tar.gz
          if-no-files-found: error

  publish:
    name: publish to PyPI
    if: startsWith(github.ref, 'refs/tags/v')
    needs: [wheel, sdist]
    runs-on: ubuntu-24.04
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
