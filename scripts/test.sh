#!/usr/bin/env bash
# The project's test command: installs what the tests need, then runs every test of the workspace.
#   - Mesa's software Vulkan (lavapipe), Xvfb and xdotool (Debian packages) for the viewer's
#     offscreen-render, UI and real-window tests; with them in place those tests must run
#     (FR_REQUIRE_GPU_TESTS=1), never skip;
#   - the Khronos glTF validator (npm), so the tests check every GLB fr writes;
# then `cargo clippy --workspace --all-targets -- -D warnings` (lints are errors),
# `cargo test --workspace`, then the Python package (crates/fr-py, dev profile) built once into
# a venv under target/ (with pytest, numpy and Ray 2.60) and its pytest tests.
set -euo pipefail
cd "$(dirname "$0")/.."

viewer_pkgs="mesa-vulkan-drivers libvulkan1 libegl1 libegl-mesa0 xvfb xauth libxcursor1 libxi6 libxkbcommon-x11-0 xdotool"
missing=""
for p in $viewer_pkgs; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing="$missing $p"
done
if [ -n "${missing// /}" ]; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
    apt-get update -q
    DEBIAN_FRONTEND=noninteractive apt-get install -y -q --no-install-recommends $viewer_pkgs
  else
    echo "test.sh: missing packages ($missing) and not root: the viewer's GPU/window tests will be skipped" >&2
  fi
fi
if command -v Xvfb >/dev/null 2>&1 && command -v xdotool >/dev/null 2>&1 && ls /usr/share/vulkan/icd.d/lvp_icd*.json >/dev/null 2>&1; then
  export FR_REQUIRE_GPU_TESTS=1
fi

if command -v npm >/dev/null 2>&1; then
  if [ ! -d .tools/node_modules/gltf-validator ]; then
    mkdir -p .tools
    npm install --silent --no-audit --no-fund --prefix .tools gltf-validator@2.0.0-dev.3.10
  fi
  export GLTF_VALIDATOR_DIR="$PWD/.tools"
  export FR_REQUIRE_GLTF_VALIDATOR=1
else
  echo "test.sh: npm not found: GLB files will not be checked by the Khronos validator" >&2
fi
# Lints before tests: a lint fails the run in seconds once the tree is built. (Clippy checks
# the dependencies in its own metadata-only mode, so it does not reuse the test build's
# compiled dependencies; see the README for what it adds to a clean CI run.)
cargo clippy --workspace --all-targets -- -D warnings
cargo test --workspace

# Python: `pip install ./crates/fr-py` (the README's command) into target/py-venv, then pytest.
if ! python3 -c "import ensurepip, venv" >/dev/null 2>&1; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
    apt-get update -q
    DEBIAN_FRONTEND=noninteractive apt-get install -y -q --no-install-recommends python3-venv python3-pip
  fi
fi
venv="$PWD/target/py-venv"
[ -x "$venv/bin/python" ] || python3 -m venv "$venv"
"$venv/bin/python" -m pip install -q --disable-pip-version-check pytest numpy "ray==2.60.0"
# The dev profile (the workspace's settings, mirrored in crates/fr-py/Cargo.toml) reuses much of
# what `cargo test` just compiled into target/; users' `pip install ./crates/fr-py` builds release.
MATURIN_PEP517_ARGS="--profile dev" CARGO_TARGET_DIR="$PWD/target" "$venv/bin/python" -m pip install -q --disable-pip-version-check ./crates/fr-py
FR_BIN="$PWD/target/debug/fr" "$venv/bin/python" -m pytest -q crates/fr-py/tests
