#!/usr/bin/env bash
# The Python client's checks, run by .ci/run after the Rust tests: a venv with
# the pinned tools, the package installed as integrators install it
# (pip install ./client/python), the stubs compared with proto/, ruff, mypy,
# then pytest against the built locus-server and locus binaries, which also
# runs examples/python/controller.py --check against a fresh server
# (tests/test_example.py: it fails unless the example finds the part and
# records the pick).
set -euo pipefail
cd "$(dirname "$0")/../.."
venv=${LOCUS_PY_VENV:-target/py-venv}
if [[ ! -x $venv/bin/python ]]; then
  python3 -m venv "$venv"
fi
"$venv/bin/pip" install --quiet --disable-pip-version-check -r client/python/requirements-dev.txt
"$venv/bin/pip" install --quiet --disable-pip-version-check --force-reinstall --no-deps ./client/python
"$venv/bin/python" client/python/scripts/gen_stubs.py --check
(cd client/python && "../../$venv/bin/ruff" check . ../../examples/python && "../../$venv/bin/ruff" format --check . ../../examples/python && "../../$venv/bin/mypy")
# The same feature set as `cargo test --workspace` (dev-dependencies on), so
# after the tests this only links the binaries; `-p locus-server -p
# locus-client` resolves other features and recompiled the server (160 s).
cargo build --locked --workspace --bins --tests
# Run from tests/ so `import locus` is the installed package, not the source tree.
(cd client/python && "../../$venv/bin/python" -m pytest -q -p no:cacheprovider tests)
