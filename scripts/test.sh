#!/usr/bin/env bash
# The project's test command: installs what the tests need, then runs every test of the workspace.
#   - the Khronos glTF validator (npm), so the tests check every GLB fr writes;
# then `cargo test --workspace`.
set -euo pipefail
cd "$(dirname "$0")/.."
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
cargo test --workspace
