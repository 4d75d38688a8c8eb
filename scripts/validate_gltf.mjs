#!/usr/bin/env node
// Validates glTF / GLB files with the Khronos glTF validator and exits non-zero on any error.
//
//   node scripts/validate_gltf.mjs [--warnings-as-errors] FILE.glb [FILE.gltf ...]
//
// Needs the validator package: `npm install gltf-validator@2.0.0-dev.3.10`, in the repository,
// the current directory, /tmp, or the folder named by GLTF_VALIDATOR_DIR (its node_modules'
// parent). Exit status: 0 all valid, 1 some file has errors (or warnings, with the flag),
// 2 usage error / validator not found / a file could not be read.
import { createRequire } from 'node:module';
import { readFile } from 'node:fs/promises';
import path from 'node:path';
import { fileURLToPath } from 'node:url';

const require = createRequire(import.meta.url);
const scriptDir = path.dirname(fileURLToPath(import.meta.url));

function loadValidator() {
  const paths = [process.env.GLTF_VALIDATOR_DIR, process.cwd(), scriptDir, path.join(scriptDir, '..'), '/tmp']
    .filter(Boolean);
  try {
    return require(require.resolve('gltf-validator', { paths }));
  } catch (e) {
    console.error('gltf-validator not found (searched: ' + paths.join(', ') + ').');
    console.error('Install it with: npm install gltf-validator@2.0.0-dev.3.10');
    process.exit(2);
  }
}

const args = process.argv.slice(2);
const strict = args.includes('--warnings-as-errors');
const files = args.filter((a) => a !== '--warnings-as-errors');
if (files.length === 0) {
  console.error('usage: node scripts/validate_gltf.mjs [--warnings-as-errors] FILE...');
  process.exit(2);
}

const validator = loadValidator();
let failed = false;
for (const file of files) {
  let bytes;
  try {
    bytes = new Uint8Array(await readFile(file));
  } catch (e) {
    console.error(`${file}: cannot read: ${e.message}`);
    process.exit(2);
  }
  const report = await validator.validateBytes(bytes, {
    uri: path.basename(file),
    maxIssues: 100,
    // .gltf files may reference .bin and image files beside them.
    externalResourceFunction: (uri) =>
      readFile(path.join(path.dirname(file), decodeURIComponent(uri))).then((b) => new Uint8Array(b)),
  });
  const { numErrors, numWarnings, numInfos, numHints, messages } = report.issues;
  console.log(`${file}: ${numErrors} errors, ${numWarnings} warnings, ${numInfos} infos, ${numHints} hints`);
  for (const m of messages) {
    if (m.severity <= 1) {
      const kind = m.severity === 0 ? 'error' : 'warning';
      console.log(`  ${kind} ${m.code} at ${m.pointer ?? m.offset ?? ''}: ${m.message}`);
    }
  }
  if (numErrors > 0 || (strict && numWarnings > 0)) failed = true;
}
process.exit(failed ? 1 : 0);
